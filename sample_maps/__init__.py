"""Package marker (data files live beside it)."""
