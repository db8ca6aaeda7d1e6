"""Regenerate the two pictures in the docs: the leaderboard page and one run's success grid.

    python scripts/docs_images.py            # writes docs/img/leaderboard.png and docs/img/grid-peg.png

The page is the committed ``leaderboards/`` rendered by ``clbench leaderboard render`` and
photographed by headless Chromium; the grid is ``finetune`` on ``peg`` (seed 0, 20 epochs: a
picture of the figure, not a result).  Both are reduced to a 64-colour palette to stay small.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "img"


def _small_png(src: Path, dst: Path, width: int) -> None:
    img = Image.open(src).convert("RGB")
    if img.width > width:
        img = img.resize((width, round(img.height * width / img.width)), Image.LANCZOS)
    img.quantize(colors=64, method=Image.Quantize.MEDIANCUT).save(dst, optimize=True)


def leaderboard_page(work: Path) -> None:
    from clbench import leaderboard as lb

    boards = work / "boards"
    boards.mkdir()
    for csv in (ROOT / "leaderboards").glob("*.csv"):
        shutil.copy(csv, boards / csv.name)
    _, page = lb.render(boards)
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        raise SystemExit("docs_images: chromium is needed for the page (apt-get install chromium)")
    shot = work / "page.png"
    subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", f"--user-data-dir={work / 'profile'}",
                    f"--screenshot={shot}", "--window-size=1400,1100", page.as_uri()], capture_output=True, timeout=180, check=True)
    _small_png(shot, OUT / "leaderboard.png", 1000)


def grid_figure(work: Path) -> None:
    from clbench.protocol import run

    result = run("finetune", "peg", seed=0, out=work / "runs", overrides=["epochs=20"], record=True)
    _small_png(result.path / "figures" / "grid-after-peg-peg.png", OUT / "grid-peg.png", 540)


def main() -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        leaderboard_page(Path(tmp))
        grid_figure(Path(tmp))
    for p in sorted(OUT.glob("*.png")):
        print(f"{p.relative_to(ROOT)}: {p.stat().st_size / 1024:.0f} KB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
