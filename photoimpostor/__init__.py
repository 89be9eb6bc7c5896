"""The photoimpostor command line: a thin layer over the stage functions of each package."""
