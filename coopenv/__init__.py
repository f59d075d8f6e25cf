"""coopenv: the cooperative-perception environment and its command line."""
