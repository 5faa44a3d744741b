"""Ingest: a capture folder → arrays and manifest rows (discovery, units, images, stereo pairs, video, ZED
recordings, set alignment, and the run that ties them together)."""
