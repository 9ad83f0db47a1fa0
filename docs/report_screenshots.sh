#!/usr/bin/env bash
# Screenshots of a `silkjax fit` report as a person sees it, taken with headless Chromium:
# docs/report-1.png, docs/report-2.png, ... (the page cut into screen-sized parts).
#   docs/report_screenshots.sh [RESULTS_FOLDER]
# Without a folder it simulates a 256x256 satin and fits it first (a few minutes on 2 cores).
# Installs Debian's chromium when it is missing and this runs as root.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
repo=$(dirname "$here")
if ! command -v chromium >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "report_screenshots: installing chromium ..." >&2
    apt-get update -qq && apt-get install -y -qq chromium >/dev/null
  else
    echo "report_screenshots: needs chromium (Debian: apt-get install chromium)" >&2
    exit 1
  fi
fi
results=${1:-}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
if [ -z "$results" ]; then
  "$repo/dev" silkjax simulate "$tmp/dataset" --size 256
  "$repo/dev" silkjax fit "$tmp/dataset" --out "$tmp/fit" --quiet
  results=$tmp/fit
fi
[ -f "$results/report.html" ] || { echo "report_screenshots: no $results/report.html" >&2; exit 1; }
chromium --headless --no-sandbox --disable-gpu --hide-scrollbars --window-size=1320,12000 \
  --screenshot="$tmp/page.png" "file://$(cd "$results" && pwd)/report.html" 2>/dev/null
# cut the tall page into parts of about one screen, dropping the blank space after the page
"$repo/.venv/bin/python" - "$tmp/page.png" "$here" <<'EOF'
import sys

import numpy as np
from matplotlib import image

page = image.imread(sys.argv[1])[..., :3]
ink = np.flatnonzero((page < 0.97).any(axis=(1, 2)))
page = page[: ink[-1] + 20] if ink.size else page
rows = np.flatnonzero((page > 0.97).all(axis=(1, 2)))  # blank rows: where a cut is clean
part, start, k = 1500, 0, 1
while start < len(page):
    end = min(start + part, len(page))
    if end < len(page):
        near = rows[(rows > start + part // 2) & (rows <= end)]
        end = int(near[-1]) if near.size else end
    image.imsave(f"{sys.argv[2]}/report-{k}.png", page[start:end])
    print(f"{sys.argv[2]}/report-{k}.png")
    start, k = end, k + 1
EOF
