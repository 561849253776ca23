"""Visual interpretation: camera capture, promptable segmentation, 3D localization, tracking."""
