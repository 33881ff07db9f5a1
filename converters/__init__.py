"""Per-source adapters on shared conversion machinery: one folder per source (see registry.py)."""
