"""photoimpostor."""
