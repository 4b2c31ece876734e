"""Render a session's default NeXus plot as a generic viewer shows it (silx's DataViewer, the
widget behind ``silx view``), to a PNG: ``python scripts/session_default_view.py SESSION.h5
OUT.png``. Used for docs/screenshots/session-default-plot.png (docs/session-format.md)."""

from __future__ import annotations

import os
import sys


def main(argv: list[str]) -> int:
    session, out = argv
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    import silx.io
    from silx.gui import qt
    from silx.gui.data.DataViewerFrame import DataViewerFrame
    from silx.io.nxdata import get_default

    app = qt.QApplication.instance() or qt.QApplication([])
    f = silx.io.open(session)
    nxd = get_default(f)
    if nxd is None:
        print(f"{session}: no default NXdata", file=sys.stderr)
        return 2
    viewer = DataViewerFrame()
    viewer.resize(900, 700)
    viewer.setData(nxd.group)  # what `silx view` shows for the entry's default
    viewer.show()
    for _ in range(20):
        app.processEvents()
    viewer.grab().save(out)
    print(f"{out}: {nxd.group.name}, signal {nxd.signal.name}, axes {nxd.axes_dataset_names}")
    viewer.close()
    f.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
