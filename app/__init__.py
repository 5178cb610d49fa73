"""MPC Lab's web layer: the server, its API, the Viser scene and the sessions (imports
``mpclab.core``, never the reverse)."""

from importlib import resources
from pathlib import Path


def static_dir() -> Path:
    """The page's folder (package data of ``mpclab.static``)."""
    return Path(str(resources.files("mpclab.static")))
