"""robustloc.sim."""
