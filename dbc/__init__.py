"""The bus contract: ``clutch.dbc``, shipped as package data so an installed copy finds it too."""

from importlib.resources import files
from pathlib import Path

DBC_PATH: Path = Path(str(files(__name__) / "clutch.dbc"))
