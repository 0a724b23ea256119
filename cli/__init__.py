"""The closet command line."""
