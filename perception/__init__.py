"""Cooperative LiDAR perception: geometry, boxes and AP evaluation; the detector builds on these."""
