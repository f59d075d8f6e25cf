"""Detector presets as YAML files; load them with perception.models.config.load_preset."""
