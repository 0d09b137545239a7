#!/usr/bin/env bash
# The system packages that `make setup` cannot install with pip: the EGL / GL / GLES loaders and
# Mesa's software driver (llvmpipe, in swrast_dri.so) that MuJoCo's offscreen EGL rendering
# needs, and Python's venv module. Exit 0 when all are there; otherwise print the one apt line
# that installs what is missing (the same list .ci/run installs) and exit 2.
#
#   bash tools/check_system.sh             # what `make setup` runs before it builds .venv
#
# Read from the environment (the tests use them to stand in for another machine):
#   PYTHON                  the interpreter whose venv module is checked (default python3)
#   CFGDP_LDCONFIG_OUTPUT   a file with `ldconfig -p`'s output, read instead of running it
#   CFGDP_DRI_DIRS          the directories searched for Mesa's swrast_dri.so (space-separated)
#   CFGDP_SKIP_SYSTEM_CHECK=1  skip the check (e.g. a GPU machine that renders with its driver's EGL)
set -u
[ "${CFGDP_SKIP_SYSTEM_CHECK:-}" = 1 ] && exit 0
PYTHON=${PYTHON:-python3}
APT_GL="libegl1 libgl1 libgl1-mesa-dri libgles2"

if [ -n "${CFGDP_LDCONFIG_OUTPUT:-}" ]; then
    libs=$(cat "$CFGDP_LDCONFIG_OUTPUT") || exit 2
elif command -v ldconfig >/dev/null || [ -x /sbin/ldconfig ]; then
    libs=$( (command -v ldconfig >/dev/null && ldconfig -p) || /sbin/ldconfig -p)
else
    echo "check_system: no ldconfig here (not a glibc Linux?): the EGL libraries are not checked" >&2
    libs=SKIP
fi

missing=()
if [ "$libs" != SKIP ]; then
    for lib in libEGL.so.1 libGL.so.1 libGLESv2.so.2; do
        grep -q "^[[:space:]]*$lib " <<<"$libs" || missing+=("$lib")
    done
    found_dri=
    for d in ${CFGDP_DRI_DIRS:-/usr/lib/*/dri /usr/lib64/dri /usr/lib/dri}; do
        [ -e "$d/swrast_dri.so" ] && found_dri=1 && break
    done
    [ -n "$found_dri" ] || missing+=("Mesa's software driver swrast_dri.so")
fi
apt="$APT_GL"
[ ${#missing[@]} -gt 0 ] || apt=
if ! "$PYTHON" -c "import ensurepip, venv" >/dev/null 2>&1; then
    missing+=("$PYTHON -m venv (the venv / ensurepip modules)")
    apt="$apt python3-venv"
fi
[ ${#missing[@]} -eq 0 ] && exit 0

{
    echo "make setup: missing system packages:"
    for m in "${missing[@]}"; do echo "  - $m"; done
    [ -n "${apt%% python3-venv}" ] && echo "(MuJoCo renders the cameras through EGL: Mesa's software renderer on a machine without a GPU.)"
    echo "Install them with:"
    echo
    echo "  sudo apt-get install -y ${apt# }"
    echo
    echo "then run make again (CFGDP_SKIP_SYSTEM_CHECK=1 skips this check)."
} >&2
exit 2
