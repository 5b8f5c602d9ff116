"""E2VID models, checkpoint loading and the three-part split."""
