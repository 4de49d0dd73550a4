"""robustloc.service."""
