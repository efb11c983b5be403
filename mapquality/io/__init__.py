"""Map and trajectory readers and writers."""
