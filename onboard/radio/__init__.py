"""Radio measurement sources and their wire formats."""
