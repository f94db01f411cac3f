"""Pictures of ``nvos select`` runs on captures without masks (RESULTS ``## LLFF fern and flower``): one row per
run, its strokes on the reference view | the cut-out there | the cut-out in another view.

    python benchmarks/figures_llff.py benchmarks/figures/fern_selection.png out/fern:image012:image001 \\
        [out/fern-no-depth-prior:image012:image001 ...]

Each ``RUN:REF:VIEW`` names an ``nvos select --out RUN`` folder, its reference view and the view to show.
"""

from __future__ import annotations

import sys
from pathlib import Path

from figures_fitted import stacked, strip, write


def main() -> int:
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    out, rows = Path(sys.argv[1]), []
    for spec in sys.argv[2:]:
        try:
            run, ref, view = spec.rsplit(":", 2)
        except ValueError:
            raise SystemExit(f"{spec!r}: expected RUN:REF:VIEW (an nvos select --out folder, two view names)") from None
        run = Path(run)
        rows.append(strip([run / "scribbles_overlay.png", run / "views" / f"{ref}_cutout.png",
                           run / "views" / f"{view}_cutout.png"], 189, f"run nvos select --out {run} first"))
    write(out, stacked(rows))
    print(f"wrote {out} ({len(rows)} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
