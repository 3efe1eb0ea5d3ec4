"""Helpers of the docs build (kept in an importable module: sphinx pickles its config)."""
from __future__ import annotations

import inspect
import shutil
from pathlib import Path

from sphinx_gallery.scrapers import figure_rst

__all__ = ["SavedFigureScraper", "init_signature"]


class SavedFigureScraper:
    """Embeds the PNG files a tutorial block writes under ``figures/`` beside the tutorial.

    The library's plotting functions (``torchrl_tdqc.plotting``) write files, not pyplot
    figures. Tutorials save them under ``figures/`` (relative to the working directory, which
    sphinx-gallery sets to the tutorial's folder), and this scraper moves each new file into
    the gallery's image folder right after the block that made it, so it shows where the code
    made it.
    """

    def __repr__(self) -> str:  # sphinx-gallery keys its cache on the scrapers' repr
        return "SavedFigureScraper"

    def __call__(self, block, block_vars, gallery_conf) -> str:
        folder = Path(block_vars["src_file"]).parent / "figures"
        images = []
        if folder.is_dir():
            for png in sorted(folder.glob("*.png"), key=lambda p: p.stat().st_mtime):
                target = next(block_vars["image_path_iterator"])
                shutil.move(str(png), target)
                images.append(target)
            shutil.rmtree(folder, ignore_errors=True)
        return figure_rst(images, gallery_conf["src_dir"])


def init_signature(app, what, name, obj, options, signature, return_annotation):
    """Shows ``__init__``'s signature for classes whose base hides it behind ``__new__``.

    TorchRL's ``LossModule`` and tensordict's ``TensorDictModuleBase`` define
    ``__new__(cls, *args, **kwargs)``, which autodoc reports instead of the constructor's
    keyword-only arguments. Annotations are left to the parameter descriptions.
    """
    if what != "class" or signature != "(*args, **kwargs)":
        return None
    try:
        sig = inspect.signature(obj.__init__)
    except (TypeError, ValueError):
        return None
    params = [p.replace(annotation=inspect.Parameter.empty) for p in list(sig.parameters.values())[1:]]
    return str(sig.replace(parameters=params, return_annotation=inspect.Signature.empty)), None
