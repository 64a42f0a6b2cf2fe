#!/bin/bash
# Real-kernel V4L2 capture test for graspd's camera module (see docs/spec/v4l2-vm-test.md).
#
# Boots Debian's stock kernel in QEMU (KVM when it works, else TCG), loads vivid (YUYV at
# many sizes, fault injection) and v4l2loopback (MJPEG at any size), and runs the static
# `graspd-vm-probe` (tests/camera/vm_probe), which uses graspd's own V4L2 code and prints
# `RESULT <name> PASS|FAIL ...` lines on the serial console. This script parses them.
#
# Exit: 0 all checks passed, 1 a check failed or was missing, 77 qemu cannot run here (skip).
# Env: CAMERA_VM_WORK (cache dir), ACCEL=auto|kvm|tcg, VM_TIMEOUT (s, default 420),
#      LOOPBACK=0 to skip MJPEG, UPDATE_GOLDEN=1 to rewrite the golden hash.
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
REPO=$(cd "$HERE/../.." && pwd)
WORK=${CAMERA_VM_WORK:-${CARGO_TARGET_DIR:-$REPO/target}/camera-vm}
PROBE_TARGET=${CAMERA_VM_PROBE_TARGET:-${CARGO_TARGET_DIR:-$REPO/target}/camera-vm-probe}
ACCEL=${ACCEL:-auto}
LOOPBACK=${LOOPBACK:-1}
GOLDEN_FILE="$HERE/golden-vivid-640x480-rgb.sha256"
VIVID_ARGS="n_devs=1 node_types=0x1 multiplanar=1"
T0=$(date +%s.%N)
# apt-get download as root warns that _apt cannot write here; only real errors matter.
dl() { apt-get download "$@" >/dev/null 2>"$WORK/apt-download.log" || { cat "$WORK/apt-download.log" >&2; echo "FAIL: apt-get download $*"; exit 1; }; }
log() { printf '[vm-capture-test %5.1fs] %s\n' "$(echo "$(date +%s.%N) - $T0" | bc 2>/dev/null || echo 0)" "$*" >&2; }
mkdir -p "$WORK"

# --- host tools --------------------------------------------------------------------------
need_pkgs=()
command -v qemu-system-x86_64 >/dev/null || need_pkgs+=(qemu-system-x86)
command -v cpio >/dev/null || need_pkgs+=(cpio)
command -v modprobe >/dev/null || need_pkgs+=(kmod)
command -v bc >/dev/null || need_pkgs+=(bc)
command -v python3 >/dev/null || need_pkgs+=(python3)
if [ "$LOOPBACK" = 1 ]; then
  command -v make >/dev/null || need_pkgs+=(make)
  command -v strip >/dev/null || need_pkgs+=(binutils)
fi
if [ ${#need_pkgs[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    log "installing ${need_pkgs[*]}"
    apt-get install -y --no-install-recommends "${need_pkgs[@]}" >"$WORK/apt.log" 2>&1 ||
      { apt-get update >>"$WORK/apt.log" 2>&1 && apt-get install -y --no-install-recommends "${need_pkgs[@]}" >>"$WORK/apt.log" 2>&1; } || true
  fi
fi
if ! qemu-system-x86_64 --version >/dev/null 2>&1; then
  echo "SKIP: qemu-system-x86_64 cannot run on this machine (not installed and apt-get failed or not root)"
  exit 77
fi
for t in cpio modprobe depmod python3; do
  command -v $t >/dev/null || { echo "FAIL: host tool $t missing"; exit 1; }
done

# --- pinned Debian kernel (the ABI that linux-image-amd64 depends on) ----------------------
cd "$WORK"
kpkg() { apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/{print $2; exit}'; }
KPKG=${KERNEL_PKG:-$(kpkg)}
if [ -z "$KPKG" ] && [ "$(id -u)" = 0 ]; then   # fresh container: no package lists yet
  apt-get update >"$WORK/apt-update.log" 2>&1 || true
  KPKG=$(kpkg)
fi
[ -n "$KPKG" ] || { echo "FAIL: cannot resolve the linux-image-amd64 kernel package"; exit 1; }
KVER=${KPKG#linux-image-}
if [ ! -f "kernel-$KVER/.done" ]; then
  log "downloading $KPKG"
  rm -rf "kernel-$KVER" && mkdir -p "kernel-$KVER"
  (cd "kernel-$KVER" && dl "$KPKG")
  dpkg-deb --fsys-tarfile "kernel-$KVER/${KPKG}"_*.deb | tar -C "kernel-$KVER" -x --wildcards \
      './boot/vmlinuz-*' './lib/modules/*/kernel/drivers/media/*' './lib/modules/*/modules.*'
  # Boot the ELF vmlinux (PVH entry): skips XZ decompression, which is slow under TCG.
  python3 "$HERE/extract-vmlinux.py" "kernel-$KVER/boot/vmlinuz-$KVER" "kernel-$KVER/vmlinux"
  depmod -b "$PWD/kernel-$KVER" "$KVER"
  rm -f "kernel-$KVER/${KPKG}"_*.deb "kernel-$KVER/boot/vmlinuz-$KVER"
  touch "kernel-$KVER/.done"
fi
if [ ! -f busybox ]; then
  log "downloading busybox-static"
  rm -rf bb && mkdir bb && (cd bb && dl busybox-static)
  dpkg-deb --fsys-tarfile bb/busybox-static_*.deb | tar -xO ./bin/busybox > busybox
  chmod +x busybox && rm -rf bb
fi
LB_KO=""
if [ "$LOOPBACK" = 1 ]; then
  if [ ! -f "v4l2loopback-$KVER.ko" ]; then
    if [ ! -d "/usr/src/linux-headers-$KVER" ] && [ "$(id -u)" = 0 ]; then
      log "installing linux-headers-$KVER (to build v4l2loopback)"
      apt-get install -y --no-install-recommends "linux-headers-$KVER" >"$WORK/apt-headers.log" 2>&1 || true
    fi
    [ -d "/usr/src/linux-headers-$KVER" ] || { echo "FAIL: linux-headers-$KVER missing; install it or run with LOOPBACK=0"; exit 1; }
    log "building v4l2loopback from the Debian source package"
    rm -rf lbsrc && mkdir lbsrc && (cd lbsrc && dl v4l2loopback-dkms)
    dpkg-deb -x lbsrc/v4l2loopback-dkms_*.deb lbsrc
    LBDIR=$(echo "$PWD"/lbsrc/usr/src/v4l2loopback-*)
    make -s -C "/usr/src/linux-headers-$KVER" M="$LBDIR" modules >lbsrc/build.log 2>&1 || { cat lbsrc/build.log; echo "FAIL: v4l2loopback build"; exit 1; }
    strip --strip-debug -o "v4l2loopback-$KVER.ko" "$LBDIR/v4l2loopback.ko"
    rm -rf lbsrc
  fi
  LB_KO="$WORK/v4l2loopback-$KVER.ko"
fi

# --- the probe: graspd's camera code, statically linked ------------------------------------
log "building graspd-vm-probe (static glibc)"
(cd "$HERE/vm_probe" && CARGO_TARGET_DIR="$PROBE_TARGET" RUSTFLAGS='-C target-feature=+crt-static' \
   cargo build --quiet --release --target x86_64-unknown-linux-gnu)
PROBE="$PROBE_TARGET/x86_64-unknown-linux-gnu/release/graspd-vm-probe"
file "$PROBE" 2>/dev/null | grep -q "dynamically linked" && { echo "FAIL: probe is not static"; exit 1; }

# --- initramfs ------------------------------------------------------------------------------
R=$(mktemp -d); trap 'rm -rf "$R"' EXIT
mkdir -p "$R"/{bin,proc,sys,dev,tmp,jpg,lib/modules}
cp busybox "$R/bin/busybox"
cp "$PROBE" "$R/bin/probe"
modprobe -d "$PWD/kernel-$KVER" -S "$KVER" --show-depends vivid | awk '{print $2}' |
  while read -r ko; do cp "$ko" "$R/lib/modules/"; basename "$ko" >> "$R/lib/modules/order"; done
if [ -n "$LB_KO" ]; then
  cp "$LB_KO" "$R/lib/modules/v4l2loopback.ko"
  for s in "640 480" "2592 1944"; do set -- $s; "$PROBE" gen "$1" "$2" "$R/jpg/${1}x${2}.jpg" >/dev/null; done
fi
cp "$HERE/guest-test.sh" "$R/test.sh"
cat > "$R/init" <<'INIT'
#!/bin/busybox sh
/bin/busybox --install -s /bin
mount -t proc proc /proc; mount -t sysfs sys /sys; mount -t devtmpfs dev /dev
export PATH=/bin HOME=/tmp
VA=$(sed -n 's/.*vivid_args="\([^"]*\)".*/\1/p' /proc/cmdline)
for m in $(cat /lib/modules/order); do
  if [ $m = vivid.ko ]; then insmod /lib/modules/$m $VA; else insmod /lib/modules/$m; fi || echo "INSMOD_FAIL $m"
done
echo "T_VIVID_LOADED uptime=$(cut -d' ' -f1 /proc/uptime)"
cd /tmp; VIVID_ARGS="$VA" sh /test.sh; rc=$?
echo "TEST_EXIT=$rc uptime=$(cut -d' ' -f1 /proc/uptime)"
poweroff -f
INIT
chmod +x "$R/init"
(cd "$R" && find . | cpio -o -H newc --quiet) > initramfs.cpio

# --- boot -----------------------------------------------------------------------------------
if [ "$ACCEL" = auto ]; then
  # /dev/kvm may be a paravirtual KVM (kvm_pvm) that hangs a stock kernel: try a bare boot
  # that must reach a "no root" panic within 20 s, and remember the answer.
  if [ ! -f "accel-$KVER" ]; then
    a=tcg
    if [ -w /dev/kvm ] && timeout 20 qemu-system-x86_64 -accel kvm -cpu host -M pc -m 256 -nodefaults -nographic \
         -no-reboot -kernel "kernel-$KVER/vmlinux" -serial stdio -append "console=ttyS0 panic=-1" \
         </dev/null 2>/dev/null | grep -q "Kernel panic"; then
      a=kvm
    fi
    echo $a > "accel-$KVER"
  fi
  ACCEL=$(cat "accel-$KVER")
fi
case $ACCEL in kvm) A="-accel kvm -cpu host";; *) A="-accel tcg -cpu max";; esac
log "booting QEMU ($ACCEL), initramfs $(du -h initramfs.cpio | cut -f1)"
set +e
timeout "${VM_TIMEOUT:-420}" qemu-system-x86_64 $A -M pc -smp 1 -m 1024 -nodefaults -nographic -no-reboot \
  -kernel "kernel-$KVER/vmlinux" -initrd initramfs.cpio -nic none -monitor none -serial stdio \
  -append "console=ttyS0 quiet loglevel=3 panic=-1 rdinit=/init rodata=off mitigations=off vivid_args=\"$VIVID_ARGS\"" \
  </dev/null | tr -d '\r' > serial.log
qrc=${PIPESTATUS[0]}
set -e
log "QEMU exited ($qrc)"
grep -E '^(RESULT|GOLDEN|LOG|T_|TEST_EXIT|INSMOD)' serial.log >&2 || true

# --- verdict --------------------------------------------------------------------------------
fail=0
expected="refuse doctor yuyv_640x480 yuyv_1280x720 yuyv_1920x1080 golden record_replay controls drops disconnect_reconnect"
[ -n "$LB_KO" ] && expected="$expected mjpeg_640x480 mjpeg_640x480_corrupt mjpeg_2592x1944"
for name in $expected; do
  line=$(grep -E "^RESULT $name (PASS|FAIL)" serial.log | tail -1 || true)
  case "$line" in
    "RESULT $name PASS"*) echo "ok   $name";;
    "RESULT $name FAIL"*) echo "FAIL $name: ${line#RESULT $name FAIL }"; fail=1;;
    *) echo "FAIL $name: no result (guest crashed or timed out; see $WORK/serial.log)"; fail=1;;
  esac
done
got=$(sed -n 's/^GOLDEN \([0-9a-f]\{64\}\).*/\1/p' serial.log | tail -1)
if [ -z "$got" ]; then
  echo "FAIL golden_hash: no hash from the guest"; fail=1
elif [ "${UPDATE_GOLDEN:-0}" = 1 ] || [ ! -f "$GOLDEN_FILE" ]; then
  echo "$got" > "$GOLDEN_FILE"; echo "note golden_hash: wrote $got to $GOLDEN_FILE"
elif [ "$got" = "$(cat "$GOLDEN_FILE")" ]; then
  echo "ok   golden_hash $got"
else
  echo "FAIL golden_hash: got $got, golden $(cat "$GOLDEN_FILE")"; fail=1
fi
if [ "$qrc" = 124 ]; then echo "FAIL: VM timed out after ${VM_TIMEOUT:-420}s"; fail=1; fi
log "done: $([ $fail = 0 ] && echo PASS || echo FAIL) (accel $ACCEL)"
exit $fail
