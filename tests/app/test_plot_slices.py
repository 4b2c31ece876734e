"""``estimate --plot`` on a lab's sparse slice: one log-scale panel per incidence, each with
that incidence's figures from the report, red where the model does not follow the data."""

from __future__ import annotations

import matplotlib.colors as mcolors
import numpy as np

from app.plots import slices_figure
from estimation.grid import grid_angles
from estimation.profile import Profile


def test_one_log_panel_per_incidence_with_its_figures():
    phi = grid_angles(2.0)
    y = np.full((phi.size, phi.size), np.nan)
    rows = [10, 25, 40]
    for i in rows:
        y[i] = 1e-3 + np.exp(-0.5 * ((phi - (180 - phi[i])) / 4.0) ** 2)
    model = 1.1 * y
    keys = [f"{phi[i]:.10g}" for i in rows]
    report = {
        "lobe_relative_l2": {"per_incidence": {k: 0.1 * (n + 1) for n, k in enumerate(keys)}},
        "regions": {
            "lobe": {"relative_l2_mean": 0.2, "relative_l2_worst": 0.3},
            "off_lobe": {"log_rms": 0.095, "log_rms_per_incidence": dict.fromkeys(keys, 0.095)},
            "incidences_not_followed": [keys[2]],
        },
    }
    prof = Profile(np.array([0.0, 0.5, 1.0]), np.array([0.0, 0.1, 0.0]))
    fig = slices_figure(prof, phi, y, model, "brdf3d", ["a flag"], report)
    panels = [a for a in fig.axes if a.get_yscale() == "log"]
    assert len(panels) == len(rows)
    for n, (a, i) in enumerate(zip(panels, rows, strict=True)):
        title = a.get_title()
        assert f"phi_i {phi[i]:.4g}°" in title
        assert f"lobe {0.1 * (n + 1):.1%}" in title and "off ln-rms 0.10" in title
        red = mcolors.same_color(a.title.get_color(), "firebrick")
        assert red == (n == 2)
        assert a.get_ylabel() == "f (1/sr)"
    text = "\n".join(t.get_text() for a in fig.axes for t in a.texts)
    assert "worst 30.0%" in text and "flag: a flag" in text
