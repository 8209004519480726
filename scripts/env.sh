# Sourced by the project's scripts: installs libtorch (as the PyPI package torch==2.13.0)
# once into a cache folder outside the clone, and points tch's build and the binaries at it.
# Nothing here needs to be exported by hand.

MUST_TORCH_VERSION=2.13.0
MUST_CACHE="${XDG_CACHE_HOME:-$HOME/.cache}/must"
MUST_VENV="$MUST_CACHE/libtorch-$MUST_TORCH_VERSION"

must_python_torch_dir() {
    "$MUST_VENV/bin/python" -c 'import os, torch; print(os.path.dirname(torch.__file__))' 2>/dev/null
}

if [ ! -f "$MUST_VENV/.complete" ]; then
    echo "must: installing torch==$MUST_TORCH_VERSION (libtorch for tch) into $MUST_VENV" >&2
    mkdir -p "$MUST_CACHE"
    # A half-finished install from an interrupted run is started over.
    rm -rf "$MUST_VENV.partial"
    python3 -m venv "$MUST_VENV.partial" || return 1 2>/dev/null || exit 1
    "$MUST_VENV.partial/bin/pip" install --quiet --disable-pip-version-check \
        "torch==$MUST_TORCH_VERSION" safetensors numpy || return 1 2>/dev/null || exit 1
    rm -rf "$MUST_VENV"
    mv "$MUST_VENV.partial" "$MUST_VENV"
    touch "$MUST_VENV/.complete"
fi

# The Python client's dependencies (clients/python), for its test against `must serve`.
if [ ! -f "$MUST_VENV/.client-deps" ]; then
    # (python -m pip: the venv was built under another name, which its scripts' #! lines keep)
    "$MUST_VENV/bin/python" -m pip install --quiet --disable-pip-version-check \
        "msgpack>=1.0" "websockets>=13" || return 1 2>/dev/null || exit 1
    touch "$MUST_VENV/.client-deps"
fi

LIBTORCH="$(must_python_torch_dir)"
if [ -z "$LIBTORCH" ]; then
    echo "must: torch is not importable from $MUST_VENV; remove that folder and rerun" >&2
    return 1 2>/dev/null || exit 1
fi
export LIBTORCH
export LD_LIBRARY_PATH="$LIBTORCH/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
# The Python reference implementation and dataset readers use the same interpreter.
export MUST_PYTHON="$MUST_VENV/bin/python"
