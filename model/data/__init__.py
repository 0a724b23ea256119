"""Data: packed-format datasets, motions, garments, cloth solve and synthetic scans."""
