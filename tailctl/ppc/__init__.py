"""ppc layer."""
