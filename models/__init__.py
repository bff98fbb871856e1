"""MJCF assets of needle-mj (shipped in the wheel as `needle_mj.models`)."""
