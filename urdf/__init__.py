"""The IRB120 description (package data of mpclab, found through importlib.resources)."""
