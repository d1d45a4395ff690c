"""Parameter presets shipped as TOML data files (see :mod:`dea_twin.config`)."""
