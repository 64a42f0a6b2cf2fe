#!/bin/sh
# Installs what graspd's voice commands need: the PocketSphinx engine and its
# en-us model (Debian packages, loaded at run time with dlopen, so the crate
# builds without them), alsa-utils for `arecord`, and espeak-ng + sox for the
# synthetic-speech tests. Idempotent: packages already present are skipped.
#
# Usage: tests/command/setup-voice.sh [VENV_DIR]
#   VENV_DIR (or $GRASPD_VOICE_VENV) is accepted for symmetry with the other
#   setup scripts; the PocketSphinx engine needs no Python, so nothing is
#   installed into it. It is only reported.
set -eu

venv="${1:-${GRASPD_VOICE_VENV:-}}"
pkgs="libpocketsphinx3 libsphinxbase3 pocketsphinx-en-us alsa-utils espeak-ng sox"

missing=""
for p in $pkgs; do
    if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
        missing="$missing $p"
    fi
done

if [ -n "$missing" ]; then
    echo "setup-voice: installing$missing"
    export DEBIAN_FRONTEND=noninteractive
    apt-get -o DPkg::Lock::Timeout=600 install -y --no-install-recommends $missing || {
        apt-get -o DPkg::Lock::Timeout=600 update
        apt-get -o DPkg::Lock::Timeout=600 install -y --no-install-recommends $missing
    }
else
    echo "setup-voice: all packages present"
fi

model=/usr/share/pocketsphinx/model/en-us
for f in "$model/en-us/mdef" "$model/cmudict-en-us.dict"; do
    [ -e "$f" ] || { echo "setup-voice: missing $f after install" >&2; exit 1; }
done
ldconfig -p | grep -q 'libpocketsphinx\.so\.3' || { echo "setup-voice: libpocketsphinx.so.3 not found by the loader" >&2; exit 1; }

[ -n "$venv" ] && echo "setup-voice: venv $venv not needed by the pocketsphinx engine (left untouched)"
echo "setup-voice: ok (model $model)"
