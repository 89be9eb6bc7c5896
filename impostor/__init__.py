"""Impostor: bake reference views + proxy into a bundle, render it (vdtm | perpixel | refine)."""
