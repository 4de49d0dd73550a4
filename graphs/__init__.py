"""robustloc.graphs."""
