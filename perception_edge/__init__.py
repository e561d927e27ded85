"""Perception edge (emulates the Jetson + RealSense): render, detect tag36h11, PnP, publish features."""
