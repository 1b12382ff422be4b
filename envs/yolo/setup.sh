#!/usr/bin/env bash
# make setup-yolo: the Ultralytics environment (torch 2.14.1 + torchvision 0.29.1, ~6 GB).
# Built once per hash of envs/yolo/requirements.txt (+ Python version and machine) in
# ${TRAILMAP_CACHE:-${XDG_CACHE_HOME:-~/.cache}/trailmap}/venv-yolo-<hash>, outside the checkout,
# so repeated CI runs reuse it; .venv-yolo in the checkout links to it. This checkout's trailmap
# is installed into it --no-deps (editable), re-pointed whenever another checkout set it up.
set -euo pipefail
cd "$(dirname "$0")/../.."
PYTHON=${PYTHON:-python3}
REQS=envs/yolo/requirements.txt
key=$({ cat "$REQS"; "$PYTHON" -c 'import sys; print(sys.version_info[:2])'; uname -m; } |
    sha256sum | cut -c1-12)
cache=${TRAILMAP_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/trailmap}
venv=$cache/venv-yolo-$key
mkdir -p "$cache"
pip() {  # the environment's pip, without notes about index folders this machine lacks
    "$venv/bin/pip" "$@" 2>&1 | { grep -v 'is ignored: it is neither a file nor a dir' || true; }
}
exec 9>"$venv.lock"
flock 9  # one build at a time per environment

if [ ! -f "$venv/.complete" ]; then
    echo "building the yolo environment in $venv (about 6 GB, a few minutes)"
    start=$(date +%s)
    rm -rf "$venv"
    "$PYTHON" -m venv "$venv"
    pip install -q -r "$REQS"
    # ultralytics pulls opencv-python (GUI build); both share cv2/, so put headless back
    headless=$("$venv/bin/python" -c \
        'from importlib.metadata import version; print(version("opencv-python-headless"))')
    pip uninstall -q -y opencv-python
    pip install -q --force-reinstall --no-deps "opencv-python-headless==$headless"
    echo "$(du -sh "$venv" | cut -f1) in $(($(date +%s) - start)) s" > "$venv/.complete"
fi

here=$(pwd)/src/trailmap/__init__.py
if [ "$("$venv/bin/python" -c 'import trailmap; print(trailmap.__file__)' 2>/dev/null)" != "$here" ]; then
    pip install -q --no-deps -e .
fi
# ultralytics' config folder in the environment, with fonts in place (never downloaded)
"$venv/bin/python" -c 'from trailmap.perception.yolo import prepare_ultralytics as p; p()'
ln -sfn "$venv" .venv-yolo
echo "yolo environment: .venv-yolo -> $venv ($(cat "$venv/.complete"))"
