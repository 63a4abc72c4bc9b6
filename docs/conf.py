"""Sphinx configuration of the torchrl_opc docs: API reference, tutorials, experiments.

Build (from the repository root): ``.venv/bin/python -m sphinx -W -b html docs docs/_build``.
"""

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # tutorial_settings

os.environ.setdefault("WANDB_MODE", "offline")

project = "torchrl_opc"
author = "torchrl_opc developers"
release = "0.1.0"

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",  # the Google-style docstrings
    "sphinx.ext.viewcode",
    "sphinx_gallery.gen_gallery",
    "myst_parser",  # the experiments' and benchmarks' READMEs
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "tutorials/*.ipynb", "tutorials/*.py", "**/*.codeobj.json"]

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}
napoleon_google_docstring = True
napoleon_numpy_docstring = False


sphinx_gallery_conf = {
    "examples_dirs": ["../examples"],
    "gallery_dirs": ["tutorials"],
    "filename_pattern": r".*\.py$",  # every tutorial is executed at build time
    "reset_argv": "tutorial_settings.tutorial_argv",  # each tutorial's test settings
    "download_all_examples": False,
    "plot_gallery": "True",
    "abort_on_example_error": True,
}

myst_heading_anchors = 3
suppress_warnings = ["myst.xref_missing"]  # the READMEs link files of the repository

html_theme = "alabaster"
html_title = "torchrl_opc"
