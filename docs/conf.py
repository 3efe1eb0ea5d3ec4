"""Sphinx configuration of the torchrl-tdqc documentation.

Build (from the repository root; any warning or failing tutorial fails the build):

    sphinx-build -W --keep-going -b html docs docs/_build/html

Tutorials are plain Python scripts in ``docs/tutorials`` (TorchRL's convention: comment
blocks are the prose); sphinx-gallery executes every one of them at build time and writes
the pages under ``docs/auto_tutorials``; each tutorial's run time is printed in the build log.
"""
from __future__ import annotations

import importlib.util
import os
import sys
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Tutorials run on CPU, one thread each, offline (wandb never reaches the network), with
# the benchmark's cache under $TORCHRL_TDQC_HOME (CI sets it) or a folder beside the build.
os.environ.setdefault("TORCHRL_TDQC_HOME", str(ROOT / "docs" / "_build" / "tdqc-cache"))
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

# MuJoCo picks its OpenGL backend at its first import (torchrl_tdqc's import reaches it):
# off-screen osmesa where installed, for the tutorial that renders episodes.
from envs.offscreen import use_osmesa  # noqa: E402

use_osmesa()

import torchrl_tdqc  # noqa: E402
# the docs' own Sphinx helpers sit beside this file; loaded by path (docs/ is not a package)
_spec = importlib.util.spec_from_file_location("tdqc_sphinx", ROOT / "docs" / "tdqc_sphinx.py")
tdqc_sphinx = sys.modules["tdqc_sphinx"] = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tdqc_sphinx)
SavedFigureScraper, init_signature = tdqc_sphinx.SavedFigureScraper, tdqc_sphinx.init_signature

project = "torchrl-tdqc"
author = "torchrl-tdqc developers"
copyright = "2026, torchrl-tdqc developers"
release = version = torchrl_tdqc.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    # MathJax ships inside the built site (the default loads it from a CDN, so formulas
    # show as raw LaTeX when the pages are opened without a network).
    "sphinx-mathjax-offline",
    "sphinx.ext.viewcode",
    "matplotlib.sphinxext.plot_directive",
    "sphinx_gallery.gen_gallery",
]

# docs/tutorials holds the tutorial *sources* (Python scripts); their pages are generated
# into docs/auto_tutorials.
exclude_patterns = ["_build", "tutorials", "Thumbs.db", ".DS_Store"]

# -- API reference ---------------------------------------------------------------------
autosummary_generate = True
autodoc_default_options = {"members": True, "show-inheritance": True, "member-order": "bysource"}
autodoc_typehints = "description"
# TorchRL/tensordict base classes carry their own (reST-incompatible) docstrings; only our
# members are documented.
autodoc_inherit_docstrings = False
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
napoleon_custom_sections = [
    ("Keyword Args", "params_style"),
    ("Reads", "notes_style"),
    ("Writes", "notes_style"),
    ("Algorithm", "notes_style"),
]

# -- Tutorials (sphinx-gallery) --------------------------------------------------------


sphinx_gallery_conf = {
    "examples_dirs": ["tutorials"],
    "gallery_dirs": ["auto_tutorials"],
    "filename_pattern": r"/",  # execute every tutorial, not only plot_*.py
    "ignore_pattern": r"/_",  # helpers named _*.py are not tutorials
    "within_subsection_order": "FileNameSortKey",
    "backreferences_dir": "gen_modules/backreferences",
    "doc_module": ("torchrl_tdqc",),
    "image_scrapers": ("matplotlib", SavedFigureScraper()),
    "download_all_examples": False,
    "remove_config_comments": True,
    "show_memory": False,
    "capture_repr": (),  # plotting helpers return their file's path: not worth printing
    "min_reported_time": 0,
    # The execution-times pages load jQuery and DataTables from CDNs; the build log prints
    # each tutorial's time instead, so the site loads no script from outside itself.
    "write_computation_times": False,
    "reset_modules_order": "both",
    "promote_jupyter_magic": False,
    "plot_gallery": "True",
    "only_warn_on_example_error": False,
    "abort_on_example_error": False,
}

# The index figure is drawn at build time from the synthetic task (no binary files in git).
plot_include_source = False
plot_html_show_source_link = False
plot_html_show_formats = False
plot_formats = [("png", 110)]

# -- HTML ------------------------------------------------------------------------------
html_theme = "furo"
html_title = f"torchrl-tdqc {release}"

# Tutorials may warn about things users should see (e.g. one-class tasks); those warnings go
# to the page, never to sphinx's own log, so -W only trips on documentation problems.
warnings.filterwarnings("ignore", category=DeprecationWarning)


def setup(app):
    app.connect("autodoc-process-signature", init_signature)
