"""Shipped tissue presets (TOML). User presets use the same schema; see README."""
