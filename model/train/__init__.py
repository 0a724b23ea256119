"""Losses, trainer and evaluation."""
