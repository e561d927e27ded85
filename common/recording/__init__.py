"""MCAP recording, replay, recovery and reports."""
