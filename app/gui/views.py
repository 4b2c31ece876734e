"""The live views (pyqtgraph, no OpenGL): what a run or a replay shows for one plane.

:class:`LiveViews` holds, for the plane picked in its selector:

- the heat map of V (or the net current) over (phi_i, phi_r), filling as points arrive;
- a half-vector slice: V along h = (phi_i + phi_r)/2 against phi_i (measured, and the model);
- d(h), the maximum of V along each half vector (eq. 11), with the main faces found;
- the d_m curves, d(h) − V along each main face's half vector (eq. 12);
- the grazing-line intersections and their clusters, drawn in the profile frame (each face's
  intersections are relative to its anchor vertex: the end vertex for ``right``/``either``
  occluders, the start vertex for ``left``, placed with the estimate's profile and order);
- the estimated cross-section with its occluding vertices and facet normals;
- the residual V_model − V.

:meth:`LiveViews.show_data` only stores the data and marks the views dirty; :meth:`redraw`
(called by the window's QTimer) draws them. Angles in degrees.
"""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QRectF, Qt
from PySide6.QtWidgets import (
    QComboBox,
    QDoubleSpinBox,
    QGridLayout,
    QHBoxLayout,
    QLabel,
    QVBoxLayout,
    QWidget,
)

from app.gui.rundata import PlaneGrid, RunData
from app.run.live_estimate import MIN_SAMPLES
from app.run.live_estimate import LiveResult as EstimateResult
from estimation.faces import half_vector_lines

pg.setConfigOptions(background="w", foreground="k", antialias=True, imageAxisOrder="col-major")

_COLOURS = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
]


def colour(k: int) -> tuple[int, int, int]:
    return _COLOURS[k % len(_COLOURS)]


#: The smallest V range a V plot shows (V per unit width of a unit-width sample is 0.01–1): pure
#: noise then looks flat, as it is, instead of being auto-scaled into something like data.
MIN_V_RANGE = 1e-3
#: V's unit in the views: a calibrated session's V is per unit width of the sample (f gives
#: only V/W, docs/conventions.md §5); before a calibration it is relative (net current / lamp)
V_UNIT = "V (per unit width)"
LENGTH_UNIT = "(unit width)"


def _plain_axes(w: pg.PlotWidget) -> None:
    """Tick labels in the plotted unit: no automatic SI prefix (an empty plot would say
    "phi_i (deg) (x0.001)", a noise trace "V (x1e-12)")."""
    for name in ("left", "bottom"):
        w.getAxis(name).enableAutoSIPrefix(False)


def _plot(title: str, x: str, y: str) -> pg.PlotWidget:
    w = pg.PlotWidget()
    w.setTitle(title, size="10pt")
    w.setLabel("bottom", x)
    w.setLabel("left", y)
    w.showGrid(x=True, y=True, alpha=0.25)
    w.setMinimumSize(220, 180)
    _plain_axes(w)
    return w


def _title(w: pg.PlotWidget, text: str, size: str = "10pt") -> None:
    """Set a title only when it changes: a new title re-lays the plot out (~ms each; every
    redraw doing it cost the event loop tens of ms at 15 redraws a second)."""
    if getattr(w, "_title_text", None) != (text, size):
        w._title_text = (text, size)
        w.setTitle(text, size=size)


def _key(*items: tuple[str, tuple[int, int, int]]) -> str:
    """A legend as a second title line (legends inside the plot sat on the data)."""
    keys = "  ".join(
        f'<span style="color:#{r:02x}{g:02x}{b:02x}">■</span> {t}' for t, (r, g, b) in items
    )
    return f'<br><span style="font-size:7pt">{keys}</span>'


def _v_range(w: pg.PlotWidget, values: np.ndarray, top: float) -> None:
    """y from min(0, data) to at least ``top`` (the grid's largest V) and :data:`MIN_V_RANGE`."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    lo = min(0.0, float(v.min())) if v.size else 0.0
    hi = max(float(v.max()) if v.size else 0.0, top if np.isfinite(top) else 0.0, MIN_V_RANGE)
    w.setYRange(lo, hi, padding=0.05)


class HeatMap(pg.PlotWidget):
    """A grid over (phi_i, phi_r) as an image with a colour bar; NaN cells stay blank."""

    def __init__(
        self, title: str, cmap: str = "viridis", symmetric: bool = False, unit: str = V_UNIT
    ) -> None:
        super().__init__()
        self.setTitle(title, size="10pt")
        # phi_i across, phi_r up, as the command line's figures (app/plots.py): a plan's
        # "lower" side (phi_i < phi_r) is the upper-left triangle
        self.setLabel("bottom", "phi_i (deg)")
        self.setLabel("left", "phi_r (deg)")
        _plain_axes(self)
        # not aspect-locked: in a narrow cell (the adaptive panel beside the views) a locked map
        # kept its width and padded the height to φ from −300° to 480°, the data a thin diagonal
        # in the middle; the angles are always 0°–180° on both axes, so the map fills its cell
        self.getViewBox().setLimits(xMin=-5, xMax=185, yMin=-5, yMax=185)
        self.image = pg.ImageItem()
        self.addItem(self.image)
        self.symmetric = symmetric
        cm = pg.colormap.get(cmap)
        self.bar = pg.ColorBarItem(values=(0, 1), colorMap=cm, interactive=False, width=12)
        self.bar.setImageItem(self.image, insert_in=self.getPlotItem())
        self.bar.axis.setWidth(64)  # tick labels like -0.005 (45 cut them) and the unit
        self.bar.axis.enableAutoSIPrefix(False)  # ticks in the unit the label names
        # the title spans the whole row: in the view's column alone its width was the view's
        # minimum, and in a narrow map the colour bar's labels went past the widget's edge
        item = self.getPlotItem()
        item.layout.removeItem(item.titleLabel)
        item.layout.addItem(item.titleLabel, 0, 0, 1, 6)
        self.setMinimumSize(240, 200)
        self._shape: tuple[int, int] | None = None
        self.set_unit(unit)

    def set_unit(self, unit: str) -> None:
        """The colour bar's label: the quantity and its unit."""
        if getattr(self, "_unit", None) != unit:
            self._unit = unit
            self.bar.axis.setLabel(unit)

    def set_grid(self, phi: np.ndarray, grid: np.ndarray | None) -> None:
        if grid is None or not np.isfinite(grid).any():
            self.image.clear()
            return
        s = float(phi[1] - phi[0]) if len(phi) > 1 else 1.0
        finite = grid[np.isfinite(grid)]
        lo, hi = float(finite.min()), float(finite.max())
        if self.symmetric:
            m = max(abs(lo), abs(hi), 1e-300)
            lo, hi = -m, m
        if hi <= lo:
            hi = lo + (abs(lo) or 1.0) * 1e-6
        # grid[i, j] is (phi_i, phi_r); the image is indexed [x, y] = [phi_i, phi_r]
        self.image.setImage(np.asarray(grid, dtype=float), autoLevels=False, levels=(lo, hi))
        self.bar.setLevels((lo, hi))
        if self._shape != grid.shape:
            self._shape = grid.shape
            n = len(phi)
            self.image.setRect(QRectF(phi[0] - s / 2, phi[0] - s / 2, n * s, n * s))
            self.setRange(xRange=(0, 180), yRange=(0, 180), padding=0.02)


class LiveViews(QWidget):
    """The live views of one plane at a time (selector on top)."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.data: RunData | None = None
        self.results: dict[float, EstimateResult] = {}
        self._dirty = True

        self.plane = QComboBox()
        self.plane.setToolTip("the plane (theta, degrees) shown in every view")
        self.plane.currentIndexChanged.connect(self.mark_dirty)
        self.quantity = QComboBox()
        self.quantity.addItems(["V", "net current (A)"])
        self.quantity.currentIndexChanged.connect(self.mark_dirty)
        self.h_spin = QDoubleSpinBox(decimals=2, minimum=0.0, maximum=180.0, value=90.0)
        self.h_spin.setSuffix(" deg")
        self.h_spin.setToolTip("half vector h = (phi_i + phi_r)/2 of the slice")
        self.h_spin.valueChanged.connect(self._h_changed)
        self._h_auto = True  # follow the longest face until the user picks an h
        self.summary = QLabel("no data")
        self.summary.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)

        top = QHBoxLayout()
        for label, w in (
            ("Plane theta:", self.plane),
            ("Heat map:", self.quantity),
            ("Slice h:", self.h_spin),
        ):
            top.addWidget(QLabel(label))
            top.addWidget(w)
        top.addWidget(self.summary, 1)

        self.heat = HeatMap("V", "viridis")
        self.slice = _plot("half-vector slice", "phi_i (deg)", V_UNIT)
        self.dh = _plot(
            "d(h) = max V along h" + _key(("d(h)", colour(0)), ("main faces", colour(3))),
            "h (deg)",
            f"d(h) {LENGTH_UNIT}",
        )
        self.dm = _plot(
            "shadowed length d(h) - V"
            + '<br><span style="font-size:7pt">one colour a main face</span>',
            "phi_i (deg)",
            f"d_m {LENGTH_UNIT}",
        )
        self.inter = _plot(
            "grazing-line intersections"
            + '<br><span style="font-size:7pt">dots: intersections, x: occluders</span>',
            f"x {LENGTH_UNIT}",
            f"z {LENGTH_UNIT}",
        )
        self.inter.setAspectLocked(True)
        self.profile = _plot("cross-section", f"x {LENGTH_UNIT}", f"z {LENGTH_UNIT}")
        self.profile.setAspectLocked(True)
        # a diverging map for the signed residual, centred on 0
        self.resid = HeatMap(
            "residual V_model - V", "CET-D1", symmetric=True, unit="V_model - V (per unit width)"
        )

        # the V heat map spans both rows and the wide first column; the six other views share
        # three columns; the estimate's text below
        grid = QGridLayout()
        grid.setSpacing(4)
        grid.addWidget(self.heat, 0, 0, 2, 1)
        small = [self.slice, self.dh, self.dm, self.inter, self.profile, self.resid]
        for k, w in enumerate(small):
            grid.addWidget(w, k // 3, 1 + k % 3)
        self.info = QLabel()
        self.info.setWordWrap(True)
        self.info.setAlignment(Qt.AlignmentFlag.AlignTop | Qt.AlignmentFlag.AlignLeft)
        self.info.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        self.info.setMaximumHeight(56)
        grid.addWidget(self.info, 2, 0, 1, 4)
        grid.setColumnStretch(0, 5)
        for c in (1, 2, 3):
            grid.setColumnStretch(c, 3)
        grid.setRowStretch(0, 1)
        grid.setRowStretch(1, 1)
        #: set by the window while the estimator works on the data shown
        self.estimating = False
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addLayout(top)
        lay.addLayout(grid, 1)

    # ------------------------------------------------------------ state
    def mark_dirty(self, *_: object) -> None:
        """The points changed (or the plane / quantity): redraw everything next time."""
        self._dirty = True
        self._dirty_est = True

    def mark_points(self) -> None:
        """New points only: the estimate views stay as they are."""
        self._dirty = True

    def _h_changed(self, *_: object) -> None:
        if not self._setting_h:
            self._h_auto = False
        self.mark_dirty()

    _setting_h = False
    _dirty_est = True
    _items_made = False

    def set_slice_h(self, h: float) -> None:
        self._setting_h = True
        try:
            self.h_spin.setValue(h)
        finally:
            self._setting_h = False

    def show_data(self, data: RunData | None) -> None:
        """Show ``data`` (drawn at the next :meth:`redraw`)."""
        self.data = data
        self._sync_planes()
        self.mark_dirty()

    def set_result(self, res: EstimateResult) -> None:
        self.results[round(res.theta_deg, 6)] = res
        self.mark_dirty()

    def clear_results(self) -> None:
        self.results.clear()
        self.mark_dirty()

    def _sync_planes(self) -> None:
        thetas = list(self.data.thetas_deg) if self.data is not None else []
        have = [self.plane.itemData(i) for i in range(self.plane.count())]
        if have != thetas:
            current = self.plane.currentData()
            self.plane.blockSignals(True)
            self.plane.clear()
            for t in thetas:
                self.plane.addItem(f"{t:g} deg", t)
            if current in thetas:
                self.plane.setCurrentIndex(thetas.index(current))
            self.plane.blockSignals(False)

    def current_grid(self) -> PlaneGrid | None:
        if self.data is None or not self.data.planes:
            return None
        t = self.plane.currentData()
        if t is None:
            t = self.data.thetas_deg[0]
        return self.data.planes.get(round(float(t), 6))

    # ------------------------------------------------------------ drawing
    def _make_items(self) -> None:
        """Every curve is made once and updated with setData (making items is what costs)."""
        P = pg.mkPen
        self.i_slice = self.slice.plot(
            [], [], pen=None, symbol="o", symbolSize=5, symbolBrush=colour(0), name="measured"
        )
        self.i_slice_model = self.slice.plot([], [], pen=P(colour(3), width=1.5), name="model")
        self.i_dh = self.dh.plot(
            [], [], pen=P(colour(0), width=1.2), symbol="o", symbolSize=3, symbolBrush=colour(0)
        )
        self.i_faces = self.dh.plot(
            [], [], pen=None, symbol="t", symbolSize=10, symbolBrush=colour(3)
        )
        self.i_dm: list = []
        self.i_inter_prof = self.inter.plot([], [], pen=P((160, 160, 160), width=1))
        self.i_inter = pg.ScatterPlotItem(size=4, pen=None)
        self.inter.addItem(self.i_inter)
        self.i_inter_q = pg.ScatterPlotItem(size=12, symbol="x")
        self.inter.addItem(self.i_inter_q)
        self.i_stored = self.profile.plot(
            [],
            [],
            pen=P(colour(2), width=1.5, style=Qt.PenStyle.DashLine),
            name="stored/live estimate",
        )
        self.i_prof = self.profile.plot(
            [],
            [],
            pen=P(colour(0), width=2),
            symbol="o",
            symbolSize=5,
            symbolBrush=colour(0),
            name="estimate",
        )
        self.i_normals = self.profile.plot(
            [], [], pen=P(colour(1), width=1.2), connect="finite", name="facet normals"
        )
        self.i_occ = self.profile.plot(
            [],
            [],
            pen=None,
            symbol="x",
            symbolSize=12,
            symbolPen=P(colour(3), width=2),
            symbolBrush=colour(3),
            name="occluders",
        )

    def redraw(self, force: bool = False) -> bool:
        """Draw if something changed; returns True when it drew."""
        if not (self._dirty or force):
            return False
        if not self._items_made:
            self._make_items()
            self._items_made = True
        est_too = self._dirty_est or force
        self._dirty = self._dirty_est = False
        g = self.current_grid()
        res = self.results.get(round(g.theta_deg, 6)) if g is not None else None
        est = res.estimate if res is not None else None
        lines = self._lines(g) if g is not None and np.isfinite(g.V).any() else []
        self._draw_heat(g)
        self._draw_slice(g, est)
        self._draw_dh(lines, est)
        if est_too:
            self._draw_dm(lines, est)
            self._draw_intersections(est)
            self._draw_profile(g, est)
            self._draw_residual(g, res)
        self._draw_info(g, res)
        return True

    def _draw_heat(self, g: PlaneGrid | None) -> None:
        if g is None:
            self.heat.set_grid(np.array([1.0]), None)
            return
        if self.quantity.currentIndex() == 1:
            _title(self.heat, f"net current (A), theta {g.theta_deg:g} deg")
            self.heat.set_unit("net current (A)")
            self.heat.set_grid(g.phi, g.signal)
        else:
            calibrated = self.data is not None and self.data.calibrated
            kind = "V" if calibrated else "V (no calibration yet: see net current)"
            _title(self.heat, f"{kind}, theta {g.theta_deg:g} deg")
            self.heat.set_unit(V_UNIT if calibrated else "V (relative, uncalibrated)")
            self.heat.set_grid(g.phi, g.V)

    def _draw_slice(self, g: PlaneGrid | None, est) -> None:
        if g is None:
            self.i_slice.setData([], [])
            self.i_slice_model.setData([], [])
            return
        if self._h_auto and est is not None and est.faces:
            self.set_slice_h(max(est.faces, key=lambda f: f.length).h_deg)
            self._dirty = False
        h = self.h_spin.value()
        s = g.step_deg
        m = int(round(2 * h / s))
        h = m * s / 2
        _title(
            self.slice,
            f"slice h = {h:g} deg" + _key(("measured", colour(0)), ("model", colour(3))),
        )
        i = np.arange(len(g.phi))
        j = m - 2 - i  # phi_i + phi_r = m·s with phi = (k+1)·s
        ok = (j >= 0) & (j < len(g.phi))
        i, j = i[ok], j[ok]
        v = g.V[i, j]
        seen = np.isfinite(v)
        self.i_slice.setData(g.phi[i][seen], v[seen])
        if est is not None and est.V_model is not None and i.size:
            self.i_slice_model.setData(g.phi[i], est.V_model[i, j])
        else:
            self.i_slice_model.setData([], [])
        _v_range(self.slice, v, float(np.nanmax(g.V)) if np.isfinite(g.V).any() else 0.0)

    def _lines(self, g: PlaneGrid):
        return half_vector_lines(g.V, g.step_deg)

    def _draw_dh(self, lines, est) -> None:
        if not lines:
            self.i_dh.setData([], [])
        else:
            h = np.array([ln.h_deg for ln in lines])
            d = np.array([np.max(ln.value) for ln in lines])
            self.i_dh.setData(h, d)
            _v_range(self.dh, d, float(d.max()))
        if est is not None and est.faces:
            self.i_faces.setData([f.alpha_deg for f in est.faces], [f.length for f in est.faces])
        else:
            self.i_faces.setData([], [])

    def _draw_dm(self, lines, est) -> None:
        curves = []
        if est is not None and est.faces:
            by_m = {ln.m: ln for ln in lines}
            for f in est.faces:
                ln = by_m.get(f.m)
                if ln is not None:
                    curves.append((ln.phi_a, f.length - ln.value))
        while len(self.i_dm) < len(curves):
            k = len(self.i_dm)
            self.i_dm.append(
                self.dm.plot(
                    [],
                    [],
                    pen=pg.mkPen(colour(k), width=1.2),
                    symbol="o",
                    symbolSize=3,
                    symbolBrush=colour(k),
                )
            )
        for k, item in enumerate(self.i_dm):
            if k < len(curves):
                item.setData(*curves[k])
            else:
                item.setData([], [])
        if curves:
            _v_range(self.dm, np.concatenate([c[1] for c in curves]), 0.0)

    def _draw_intersections(self, est) -> None:
        if est is None or est.profile is None:
            self.i_inter_prof.setData([], [])
            self.i_inter.setData([])
            self.i_inter_q.setData([])
            return
        prof = est.profile
        self.i_inter_prof.setData(prof.x, prof.z)
        pts, brushes, qs, qpens = [], [], [], []
        k = 0
        for pos, fi in enumerate(est.order):
            f = est.faces[fi]
            start = np.array([prof.x[pos], prof.z[pos]])
            end = np.array([prof.x[pos + 1], prof.z[pos + 1]])
            for o in f.occluders:
                anchor = start if o.side == "left" else end
                c = colour(k)
                k += 1
                if o.intersections:
                    p = anchor + np.asarray(o.intersections, dtype=float)
                    pts.append(p)
                    brushes += [pg.mkBrush(c)] * len(p)
                qs.append(anchor + np.asarray(o.rel, dtype=float))
                qpens.append(pg.mkPen(c, width=2))
        if pts:
            allp = np.concatenate(pts)
            self.i_inter.setData(x=allp[:, 0], y=allp[:, 1], brush=brushes)
        else:
            self.i_inter.setData([])
        if qs:
            q = np.array(qs)
            self.i_inter_q.setData(
                x=q[:, 0], y=q[:, 1], pen=qpens, brush=[p.color() for p in qpens]
            )
        else:
            self.i_inter_q.setData([])

    def _draw_profile(self, g: PlaneGrid | None, est) -> None:
        stored = (
            self.data.latest_estimate(g.theta_deg)
            if self.data is not None and g is not None
            else None
        )
        if stored is not None and len(stored.x):
            self.i_stored.setData(stored.x, stored.z)
        else:
            self.i_stored.setData([], [])
        _title(
            self.profile,
            "cross-section, normals"
            + _key(("estimate", colour(0)), ("stored", colour(2)), ("occluders", colour(3))),
        )
        if est is None or est.profile is None:
            for it in (self.i_prof, self.i_normals, self.i_occ):
                it.setData([], [])
            return
        p = est.profile
        self.i_prof.setData(p.x, p.z)
        dx, dz = np.diff(p.x), np.diff(p.z)
        length = np.hypot(dx, dz)
        scale = 0.25 * float(np.mean(length)) if length.size else 1.0
        mx, mz = p.x[:-1] + dx / 2, p.z[:-1] + dz / 2
        nx, nz = -dz / np.maximum(length, 1e-300), dx / np.maximum(length, 1e-300)
        xs = np.ravel(np.column_stack([mx, mx + scale * nx, np.full_like(mx, np.nan)]))
        zs = np.ravel(np.column_stack([mz, mz + scale * nz, np.full_like(mz, np.nan)]))
        self.i_normals.setData(xs, zs, connect="finite")
        occ = np.asarray(est.occluders_abs, dtype=float).reshape(-1, 2)
        self.i_occ.setData(occ[:, 0], occ[:, 1])

    def _draw_residual(self, g: PlaneGrid | None, res: EstimateResult | None) -> None:
        if g is None or res is None or res.estimate is None or res.estimate.V_model is None:
            self.resid.set_grid(np.array([1.0]), None)
            return
        r = res.estimate.V_model - res.V
        self.resid.set_grid(g.phi, np.where(np.isfinite(res.V), r, np.nan))

    def _no_result_text(self, g: PlaneGrid) -> str:
        """What to say while no estimate of the shown data is here."""
        stored = self.data.latest_estimate(g.theta_deg) if self.data is not None else None
        parts = []
        if self.estimating:
            parts.append(f"estimating from {g.vplane.measured} samples…")
        elif g.vplane.measured < MIN_SAMPLES:
            parts.append(f"none yet (needs at least {MIN_SAMPLES} samples with V)")
        else:
            parts.append("waiting for the estimator")
        if stored is not None:
            parts.append(
                f"stored estimate after {stored.point_count} points: {len(stored.x) - 1} facets, "
                f"residual rms {stored.residual_rms:.3g} (dashed)"
            )
        return "; ".join(parts)

    def _draw_info(self, g: PlaneGrid | None, res: EstimateResult | None) -> None:
        if g is None:
            self.summary.setText("no data")
            self.info.setText("")
            return
        n = len(self.data) if self.data is not None else 0
        self.summary.setText(
            f"{n}{_of_total(self.data)} points; plane {g.theta_deg:g} deg: {g.count} on the "
            f"{g.step_deg:g} deg grid"
        )
        if res is None:
            self.info.setText("<b>Estimate</b>: " + self._no_result_text(g))
            return
        if res.estimate is None:
            self.info.setText(
                f"<b>Estimate</b> after {res.point_count} points: not possible: {res.error}"
            )
            return
        e = res.estimate
        faces = ", ".join(f"{f.alpha_deg:.1f}" for f in sorted(e.faces, key=lambda f: f.h_deg))
        self.info.setText(
            f"<b>Estimate</b> after {res.point_count} points ({res.seconds:.2f} s): "
            f"{len(e.faces)} facets, {len(e.occluders_abs)} occluding vertices; "
            f"normals (deg): {faces}; "
            f"residual max {e.residual_max:.3g}, rms {e.residual_rms:.3g}; "
            f"joins reproducing V: {e.joins_reproducing}"
            + (" (ambiguous)" if e.joins_reproducing > 1 else "")
            + ("; refined by least squares" if e.refined else "")
            + "".join(f"<br><i>{_esc(n)}</i>" for n in e.notes[:2])
        )


def _of_total(data: RunData | None) -> str:
    """The one total, named: " of 561 reachable (595 planned)"."""
    if data is None or not data.reachable:
        return ""
    planned = f" ({data.planned} planned)" if data.planned > data.reachable else ""
    return f" of {data.reachable} reachable{planned}"


def _esc(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
