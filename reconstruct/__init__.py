"""Reconstruct: photos or a capture -> WORK folder, as resumable stages (reconstruct.pipeline):
ingest and SfM (pycolmap), undistortion, plane-sweep MVS depth (torch), the closed surface (carving +
TSDF grid) and masks, reference depth swept around that surface (and the surface snapped onto it),
TSDF fusion (Open3D) and closed proxy LODs; reconstruct.evaluate measures a WORK folder against
ground truth."""
