"""The safety service: the one owner of the e-stop latch."""
