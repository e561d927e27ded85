"""Where the project's data folders are: ``bags/`` (shipped recordings) and ``deploy/`` (Zenoh profiles).

They sit beside the packages in a checkout, not inside them (they are the repository's, edited and
reviewed as files), so they are not package data. Looked up, first hit wins:

1. ``$SIGHTLINE_HOME/<name>`` (a deployment: e.g. /opt/sightline, see deploy/systemd/);
2. the source tree the packages were imported from (a checkout or an editable install);
3. ``./<name>`` in the working directory.

When none exists the last candidate is returned, so the error that follows (file not found) names a
path the user can create or fix; :func:`candidates` lists what was tried.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV_HOME = "SIGHTLINE_HOME"
_SOURCE_TREE = Path(__file__).resolve().parent.parent  # the folder holding common/, control_host/, ...


def candidates(name: str) -> list[Path]:
    """The places searched for the data folder ``name``, in order."""
    out = []
    home = os.environ.get(ENV_HOME)
    if home:
        out.append(Path(home).expanduser() / name)
    if (_SOURCE_TREE / "pyproject.toml").is_file():
        out.append(_SOURCE_TREE / name)
    out.append(Path.cwd() / name)
    return out


def project_dir(name: str) -> Path:
    """The data folder ``name`` (``"bags"``, ``"deploy"``): the first candidate that exists."""
    tried = candidates(name)
    return next((p for p in tried if p.is_dir()), tried[-1])
