"""The menu bar: File (Open, Open recent, Export ▸, Quit), Run (the run bar's actions) and Help
(Documentation, About). Export writes what the Views tab shows (:mod:`app.gui.export`), each
file atomically; a failure is one message naming the file and the reason."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

from PySide6.QtCore import QObject
from PySide6.QtGui import QAction, QKeySequence
from PySide6.QtWidgets import QFileDialog, QMainWindow, QMessageBox

from app.gui import about, export
from app.gui.replay_controller import ReplayController
from app.gui.run_bar import RunBar
from app.gui.views_controller import ViewsController

log = logging.getLogger("app.gui")

Message = Callable[[str, str, str], None]


class Menus(QObject):
    """The window's menus; the export and help actions act on ``views`` and ``replay``."""

    def __init__(
        self,
        window: QMainWindow,
        bar: RunBar,
        views: ViewsController,
        replay: ReplayController,
        message: Message,
        session_dir: Callable[[], Path],
    ) -> None:
        super().__init__(window)
        self.window = window
        self.views = views
        self.replay = replay
        self.message = message
        self.session_dir = session_dir
        mb = window.menuBar()
        m = mb.addMenu("&File")
        self._add(m, "&Open session…", self.open_dialog, QKeySequence.StandardKey.Open)
        m.addMenu(replay.recent_menu)
        ex = m.addMenu("&Export")
        self._add(ex, "Estimate as profile &CSV…", lambda: self.export_estimate_csv())
        self._add(ex, "Estimate as 3-D structure &PLY…", lambda: self.export_structure_ply())
        self._add(ex, "&Figures as PNG…", lambda: self.export_figures())
        self._add(ex, "The points' &V as CSV…", lambda: self.export_v_csv())
        m.addSeparator()
        self._add(m, "&Quit", window.close, QKeySequence("Ctrl+Q"))
        r = mb.addMenu("&Run")
        for a in bar.actions_for_menu():
            r.addAction(a)
        h = mb.addMenu("&Help")
        self._add(h, "&Documentation", self.open_docs, QKeySequence.StandardKey.HelpContents)
        self._add(h, "&About microbrdf", self.about)

    def _add(self, menu, text: str, slot: Callable[[], object], key=None) -> QAction:
        a = QAction(text, self.window)
        if key is not None:
            a.setShortcut(QKeySequence(key))
        a.triggered.connect(slot)
        menu.addAction(a)
        return a

    # ------------------------------------------------------------ file
    def open_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(
            self.window, "Open session", "", "Sessions (*.h5 *.hdf5)"
        )
        if path:
            self.replay.open_session(path)

    def _ask(self, title: str, suffix: str, filt: str) -> str:
        base = self.replay.session.path if self.replay.active and self.replay.session else None
        stem = Path(base).with_suffix(suffix) if base else Path.cwd() / f"estimate{suffix}"
        path, _ = QFileDialog.getSaveFileName(self.window, title, str(stem), filt)
        return path

    def _done(self, what: str, fn: Callable[[], object]) -> object:
        try:
            out = fn()
        except Exception as exc:  # InputError from the writers, OSError
            self.message("error", f"Export {what}", str(exc))
            return None
        log.info("exported %s: %s", what, out)
        return out

    def export_estimate_csv(self, path: str | Path | None = None) -> object:
        """The shown plane's estimate as a profile CSV (as ``estimate --out P.csv``)."""
        g = self.views.views.current_grid()
        res = self.views.views.results.get(round(g.theta_deg, 6)) if g is not None else None
        path = path or self._ask("Export the estimate", ".csv", "Profile CSV (*.csv)")
        if not path:
            return None
        src = str(self.replay.session.path) if self.replay.active and self.replay.session else ""
        return self._done("estimate", lambda: export.export_profile_csv(path, res, src))

    def export_structure_ply(self, path: str | Path | None = None) -> object:
        data = self.views.data
        path = path or self._ask("Export the 3-D structure", ".ply", "PLY (*.ply)")
        if not path:
            return None
        step = data.step_deg if data is not None else 1.0
        return self._done(
            "structure", lambda: export.export_structure_ply(path, self.views.views.results, step)
        )

    def export_v_csv(self, path: str | Path | None = None) -> object:
        path = path or self._ask("Export the points' V", "-V.csv", "BRDF CSV (*.csv)")
        if not path:
            return None
        return self._done("V", lambda: export.export_v_csv(path, self.views.data))

    def export_figures(self, folder: str | Path | None = None) -> object:
        """Every view of the shown plane to ``<folder>/<view>.png`` (and the whole tab)."""
        folder = folder or QFileDialog.getExistingDirectory(self.window, "Export the figures")
        if not folder:
            return None
        v = self.views.views
        v.redraw(force=True)
        widgets = {"views": self.views.page, "heat-map-V": v.heat, "slice": v.slice,
                   "d-of-h": v.dh, "d-m": v.dm, "intersections": v.inter,
                   "cross-section": v.profile, "residual": v.resid}  # fmt: skip
        return self._done("figures", lambda: export.export_figures(folder, widgets))

    # ------------------------------------------------------------ help
    def open_docs(self) -> None:
        if not about.open_docs("gui.md"):
            self.message(
                "warning",
                "Documentation",
                f"no documentation beside the installed package ({about.package_dir()}): "
                "see docs/ in the project's source",
            )

    def about(self) -> None:
        box = QMessageBox(self.window)
        box.setWindowTitle("About microbrdf")
        box.setText(about.about_text(self.session_dir()))
        box.setModal(False)
        box.show()
        self.about_box = box
