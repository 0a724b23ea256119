"""Renders to PNG (software point splatting, numpy + Pillow)."""
