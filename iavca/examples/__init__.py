"""Small, fully defined test cases built in code (no files, no randomness)."""
