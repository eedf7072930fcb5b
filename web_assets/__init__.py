"""Styles, HTML templates and images of the Studio, installed as ``iil_studio.web_assets``.

Read them with :func:`asset_text` rather than by path, so they are found in a wheel too.
"""

from importlib import resources


def asset_text(name: str) -> str:
    """The text of the asset ``name`` (e.g. ``"tree.css"``)."""
    return (resources.files(__name__) / name).read_text(encoding="utf-8")
