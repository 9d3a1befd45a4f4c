"""The bundled scenarios, installed as the package data ``testbed.scenarios`` (setup.py)."""
