"""MCAP recording, replay, recovery, the run monitor (summary, live and from a bag) and reports."""
