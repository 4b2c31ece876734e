"""File → Export and the Help menu (issue 24): the estimate CSV read back by estimation.csvio to
the same numbers, the points' V CSV read back to the grid the estimator saw, the 3-D structure
PLY of two planes read back, the figures as PNG; Help → Documentation opens docs/gui.md (found
beside the package), Help → About names the version, the license and the folders."""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import QObject, QUrl, Slot
from PySide6.QtGui import QDesktopServices, QImage

from app.gui import about, export
from app.run.estimate_job import estimate_plane
from app.run.live_estimate import LiveResult
from estimation.csvio import read_brdf, read_profile
from estimation.forward import visible_measure
from estimation.profile import Profile
from estimation.structure3d import read_ply
from tests.gui.sessions import record_session


@pytest.fixture(scope="module")
def session_file(tmp_path_factory):
    return record_session(tmp_path_factory.mktemp("x") / "paper10.h5", "paper@10")


def _menu_texts(w) -> dict[str, list[str]]:
    out = {}
    for a in w.menuBar().actions():
        out[a.text().replace("&", "")] = [x.text().replace("&", "") for x in a.menu().actions()]
    return out


def test_export_a_replayed_sessions_estimate_v_and_figures(qtbot, window, session_file, tmp_path):
    w = window
    menus = _menu_texts(w)
    assert {"File", "Run", "Help"} <= set(menus)
    assert "Export" in menus["File"] and "About microbrdf" in menus["Help"]
    w.open_session(session_file)
    qtbot.waitUntil(lambda: w.source is not None and 90.0 in w.views.results, timeout=30_000)
    res = w.views.results[90.0]
    assert res.estimate is not None

    out = tmp_path / "estimate.csv"
    assert w.menus.export_estimate_csv(out) == out
    prof = read_profile(out)
    np.testing.assert_array_equal(prof.x, res.x)
    np.testing.assert_array_equal(prof.z, res.z)
    assert not list(tmp_path.glob("*.tmp*"))  # written atomically

    vcsv = tmp_path / "V.csv"
    assert w.menus.export_v_csv(vcsv) == vcsv
    table = read_brdf(vcsv)
    g = w.data.planes[90.0]
    grid = table.plane(90.0).to_grid()
    assert table.step_deg == 10.0 and len(table.value) == len(w.source) == 136
    np.testing.assert_array_equal(np.isfinite(grid), np.isfinite(g.V))
    np.testing.assert_array_equal(grid[np.isfinite(grid)], g.V[np.isfinite(g.V)])

    figs = tmp_path / "figs"
    figs.mkdir()
    paths = w.menus.export_figures(figs)
    names = {p.name for p in paths}
    assert {"views.png", "heat-map-V.png", "cross-section.png", "residual.png"} <= names
    for p in paths:
        img = QImage(str(p))
        assert not img.isNull() and img.width() > 100 and img.height() > 100, p

    # one plane: no 3-D structure, one message that says why (and nothing written)
    n = len(w.messages)
    assert w.menus.export_structure_ply(tmp_path / "s.ply") is None
    assert len(w.messages) == n + 1 and "at least two planes" in w.messages[-1][2]
    assert not (tmp_path / "s.ply").exists()


def test_export_structure_ply_of_two_planes(tmp_path):
    """The live estimates of two planes assembled and written as `estimate --out S.ply` does."""
    results = {}
    for theta, depth in ((60.0, 0.5), (90.0, 0.5)):
        prof = Profile(np.array([0.0, 0.5, 1.0]), np.array([0.0, -depth, 0.0]))
        V = visible_measure(prof, 5.0)
        est = estimate_plane(V, 5.0)
        p = est.profile.normalised()
        results[theta] = LiveResult(100, theta, p.x, p.z, est.residual_rms, 0.1, V, est)
    path = export.export_structure_ply(tmp_path / "s.ply", results, 5.0)
    mesh = read_ply(path)
    assert len(mesh.vertices) > 0 and len(mesh.faces) > 0
    assert "planes theta (deg) 60 90" in path.read_text()


def test_export_v_refuses_points_without_calibration(tmp_path):
    from app.gui.rundata import RunData

    data = RunData(10.0, (90.0,), 3)
    data.add(90.0, 20.0, 150.0, 1e-6, 1.0)  # no V: no reference yet
    with pytest.raises(Exception, match="no calibration"):
        export.export_v_csv(tmp_path / "v.csv", data)
    assert not (tmp_path / "v.csv").exists()


class _UrlCatcher(QObject):
    def __init__(self) -> None:
        super().__init__()
        self.urls: list[QUrl] = []

    @Slot(QUrl)
    def open(self, url: QUrl) -> None:
        self.urls.append(url)


def test_help_opens_the_docs_and_about_says_version_and_paths(qtbot, window, tmp_path):
    docs = about.docs_dir()
    assert docs is not None and (docs / "gui.md").is_file()
    assert docs.parent == about.package_dir().parent  # beside the package, not a parents[n]
    catcher = _UrlCatcher()
    QDesktopServices.setUrlHandler("file", catcher, "open")
    try:
        window.menus.open_docs()
    finally:
        QDesktopServices.unsetUrlHandler("file")
    assert [u.toLocalFile() for u in catcher.urls] == [str(docs / "gui.md")]
    text = about.about_text(tmp_path / "sessions", tmp_path / "data")
    assert about.version() in text and "MIT" in text
    assert str(tmp_path / "sessions") in text and str(tmp_path / "data" / "calibrations") in text
    window.menus.about()
    assert "MIT" in window.menus.about_box.text()
    window.menus.about_box.close()
