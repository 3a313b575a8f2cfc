"""The shipped configuration: every TOML file with its units, and the scenarios. A package so that
an installed `cmpc` (a wheel, pipx) carries them; read through ``configschema.CONFIG_DIR``."""
