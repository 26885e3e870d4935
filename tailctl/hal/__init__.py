"""hal layer."""
