"""Packaging beyond pyproject.toml: the bundled scenarios.

They live in the top-level ``scenarios/`` folder and install as the package data
``testbed.scenarios`` (regular and editable installs alike; see testbed/bundled.py;
the folder's ``__init__.py`` makes it a regular package, which editable installs need).
Everything else is declared in pyproject.toml.
"""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["testbed", "testbed.*"]), "testbed.scenarios"],
    package_dir={"testbed.scenarios": "scenarios"},
    package_data={"testbed.scenarios": ["*.toml"]},
)
