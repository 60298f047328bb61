"""Stereo data: the procedural generator, loaders for datasets on disk, one dataset interface."""
