"""Sightline shared code: camera model, geometry, wire formats, key expressions, configuration."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("sightline-vs")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+src"
