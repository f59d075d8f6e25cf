"""Detector presets as YAML files; load them with perception.config.load_preset."""
