"""Procedural scenes rendered with exact ground truth (poses, depth, normals, masks, mesh)."""
