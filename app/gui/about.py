"""Help → Documentation (the project's ``docs/``, opened with the desktop's viewer) and Help →
About (version, license, Qt and Python, the folders the application uses).

``docs/`` is found beside the installed ``app`` package (:mod:`importlib.resources`): in a
source checkout or an editable install that is the repository's folder; an installed wheel has
none, and the menu says so instead of opening nothing.
"""

from __future__ import annotations

import os
import platform
import sys
from importlib import metadata, resources
from pathlib import Path

from PySide6 import __version__ as pyside_version
from PySide6.QtCore import QUrl, qVersion
from PySide6.QtGui import QDesktopServices

LICENSE = "MIT"


def package_dir() -> Path:
    """The folder of the ``app`` package (as imported)."""
    return Path(str(resources.files("app")))


def docs_dir() -> Path | None:
    """The documentation folder (holding gui.md), or None when it is not installed."""
    candidates = [package_dir().parent / "docs", Path(sys.prefix) / "share" / "microbrdf" / "docs"]
    return next((d for d in candidates if (d / "gui.md").is_file()), None)


def version() -> str:
    try:
        return metadata.version("microbrdf")
    except metadata.PackageNotFoundError:
        from app import __version__

        return __version__


def about_text(session_dir: Path, data_dir: Path | None = None) -> str:
    """Rich text for Help → About."""
    docs = docs_dir()
    if data_dir is None:
        env = os.environ.get("MICROBRDF_DATA_DIR")
        if env:
            data_dir = Path(env)
        else:
            import platformdirs

            data_dir = Path(platformdirs.user_data_dir("microbrdf"))
    rows = [
        ("version", version()),
        ("license", LICENSE),
        ("Python", f"{platform.python_version()} ({sys.executable})"),
        ("Qt", f"{qVersion()} (PySide6 {pyside_version})"),
        ("package", str(package_dir())),
        ("documentation", str(docs) if docs else "not installed"),
        ("sessions", str(session_dir)),
        ("calibrations", str(data_dir / "calibrations")),
    ]
    body = "".join(f"<tr><td><b>{k}</b></td><td>{v}</td></tr>" for k, v in rows)
    return (
        "<h3>microbrdf</h3><p>In-plane BRDF acquisition on a servo goniometer and the "
        f"estimation of the micro-facet structure that produces it.</p><table>{body}</table>"
    )


def open_docs(page: str = "gui.md") -> str:
    """Open ``page`` of the documentation (or its folder) in the desktop's viewer; returns
    what was opened, or '' when there is no documentation to open."""
    docs = docs_dir()
    if docs is None:
        return ""
    target = docs / page if (docs / page).is_file() else docs
    QDesktopServices.openUrl(QUrl.fromLocalFile(str(target)))
    return str(target)
