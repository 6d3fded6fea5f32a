"""Below both `transport` and `udon_mesh`: user-facing errors, strict config parsing, the C++ kernel loader."""
