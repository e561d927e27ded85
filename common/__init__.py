"""Sightline shared code. At the root the math and configuration every service uses (camera, geometry,
relaxed_distance, tags, scenario, modes, errors); wire/, recording/, ops/ and app/ above it
(docs/architecture.md, "Layout and the dependency rule")."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("sightline-vs")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+src"
