#!/bin/bash
# Boots the stock Debian kernel under qemu (TCG) with a tiny busybox initramfs, loads the
# vivid V4L2 test driver as one webcam (or, with FOCUSD_GUEST_MODULES=uvc, the USB/IP host
# controller vhci-hcd and uvcvideo, for the emulated UVC camera the guest program plugs in
# itself) and runs a guest program (the project's backend) against it. The guest's stdout
# comes back on the serial console; lines starting with "VIVID " are the results the host
# test checks.
#
# usage: run-vivid.sh --check                    exit 0 when everything needed is here,
#                                                77 (and why on stderr) when not
#        run-vivid.sh GUEST_BINARY [ARGS...]     runs "GUEST_BINARY /dev/video0 ARGS..."
#
# env:   FOCUSD_VIVID_CACHE  kernel cache, keyed by version (default /var/cache/focusd-vivid)
#        FOCUSD_VIVID_KVER   kernel version to use (default: what linux-image-amd64 depends
#                            on, else the newest one cached)
#        FOCUSD_VIVID_WORK   work directory for the initramfs and the log (default: mktemp)
#        QEMU_TIMEOUT        seconds before qemu is killed (default 300)
#        VIVID_OPTS          vivid module options (default: one webcam input)
#        FOCUSD_GUEST_MODULES
#                            vivid (default): vivid and what it needs, loaded with
#                            VIVID_OPTS, the guest waits for /dev/video0;
#                            uvc: vhci-hcd and uvcvideo and what they need, no video device
#                            until the guest program attaches one (--check exits 77 naming
#                            the module when the kernel lacks one)
#        FOCUSD_VIVID_EXTRA_BINS
#                            space-separated executables (paths without spaces) the guest
#                            program needs besides itself: each one is copied to
#                            /opt/focusd/bin/<name> in the initramfs, with its ldd libraries
#                            (default: none)
#        FOCUSD_VIVID_EXTRA_FILES
#                            space-separated plain files (paths without spaces) the guest
#                            program reads: each one is copied to /opt/focusd/etc/<name>
#                            (default: none)
set -euo pipefail

CACHE=${FOCUSD_VIVID_CACHE:-/var/cache/focusd-vivid}
VIVID_OPTS=${VIVID_OPTS:-"n_devs=1 node_types=0x1 num_inputs=1 input_types=0x0"}
MODULE_SET=${FOCUSD_GUEST_MODULES:-vivid}
case "$MODULE_SET" in
  vivid) ORDER=order ;;
  uvc) ORDER=uvc.order ;;
  *) echo "run-vivid: FOCUSD_GUEST_MODULES=$MODULE_SET is neither vivid nor uvc" >&2; exit 1 ;;
esac
# The emulated UVC camera: USB/IP's virtual host controller and the UVC driver.
UVC_MODULES="vhci-hcd uvcvideo"

skip() { echo "run-vivid: $*" >&2; exit 77; }
die() { echo "run-vivid: $*" >&2; exit 1; }

# --- what is needed ------------------------------------------------------------------------
need_tools() {
  local t
  for t in qemu-system-x86_64 cpio gzip; do
    command -v "$t" >/dev/null || skip "$t is not installed (apt-get install qemu-system-x86 cpio)"
  done
  [ -x /bin/busybox ] || skip "/bin/busybox is missing (apt-get install busybox-static)"
  if ldd /bin/busybox >/dev/null 2>&1; then
    skip "/bin/busybox is dynamically linked (apt-get install busybox-static)"
  fi
}

# The kernel version: configured, else the current Debian one, else the newest cached.
kernel_version() {
  if [ -n "${FOCUSD_VIVID_KVER:-}" ]; then echo "$FOCUSD_VIVID_KVER"; return; fi
  local pkg
  pkg=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/{print $2; exit}' || true)
  if [ -n "$pkg" ]; then echo "${pkg#linux-image-}"; return; fi
  ls -1 "$CACHE" 2>/dev/null | grep -E '^[0-9]' | sort -V | tail -1 || true
}

# A cache is complete once it knows both module sets (uvc.missing: why the kernel has none).
cached() {
  [ -s "$CACHE/$1/vmlinux" ] && [ -s "$CACHE/$1/modules/order" ] \
    && { [ -s "$CACHE/$1/modules/uvc.order" ] || [ -s "$CACHE/$1/modules/uvc.missing" ]; }
}

can_fetch() {
  command -v apt-get >/dev/null && command -v dpkg >/dev/null && command -v depmod >/dev/null \
    && command -v modprobe >/dev/null && command -v xz >/dev/null
}

# Downloads the kernel package and keeps only what the guest needs: the ELF vmlinux (PVH
# entry: boots without in-guest decompression), vivid's modules in load order (order) and
# those of the UVC set (uvc.order; uvc.missing names a module the kernel lacks).
fetch_kernel() {
  local kver=$1 tmp pkg img off m
  mkdir -p "$CACHE"
  tmp=$(mktemp -d "$CACHE/.fetch-XXXXXX")
  trap 'rm -rf "$tmp"' RETURN
  pkg=linux-image-$kver
  echo "run-vivid: downloading $pkg into $CACHE (once per kernel version)" >&2
  (cd "$tmp" && apt-get download "$pkg" >/dev/null) || die "apt-get download $pkg failed (run apt-get update?)"
  dpkg -x "$tmp"/"${pkg}"_*.deb "$tmp/root"
  depmod -b "$tmp/root" "$kver"          # the .deb ships no modules.dep
  img=$tmp/root/boot/vmlinuz-$kver
  off=$(LC_ALL=C grep -obUaP '\xfd7zXZ\x00' "$img" | head -1 | cut -d: -f1)
  [ -n "$off" ] || die "no xz payload in $img"
  # From a file, not a pipe: xz stops after the stream and tail would die of SIGPIPE.
  tail -c +$((off + 1)) "$img" > "$tmp/payload.xz"
  xz -dc --single-stream "$tmp/payload.xz" > "$tmp/vmlinux" || die "cannot unpack vmlinux from $img"
  mkdir -p "$tmp/out/modules"
  : > "$tmp/out/modules/order"
  for m in $(modprobe -d "$tmp/root" -S "$kver" --show-depends vivid | awk '$1=="insmod"{print $2}'); do
    cp "$m" "$tmp/out/modules/"
    basename "$m" >> "$tmp/out/modules/order"
  done
  grep -q '^vivid.ko' "$tmp/out/modules/order" || die "vivid.ko is not in $pkg"
  : > "$tmp/out/modules/uvc.order"
  for name in $UVC_MODULES; do
    if ! deps=$(modprobe -d "$tmp/root" -S "$kver" --show-depends "$name" 2>/dev/null); then
      echo "kernel $kver has no module $name" > "$tmp/out/modules/uvc.missing"
      rm -f "$tmp/out/modules/uvc.order"
      break
    fi
    for m in $(echo "$deps" | awk '$1=="insmod"{print $2}'); do
      [ -e "$tmp/out/modules/$(basename "$m")" ] || cp "$m" "$tmp/out/modules/"
      grep -qx "$(basename "$m")" "$tmp/out/modules/uvc.order" || basename "$m" >> "$tmp/out/modules/uvc.order"
    done
  done
  mv "$tmp/vmlinux" "$tmp/out/vmlinux"
  rm -rf "${CACHE:?}/$kver"
  mv "$tmp/out" "$CACHE/$kver"
}

need_tools
KVER=$(kernel_version)
if [ -z "$KVER" ]; then
  skip "no kernel version known: no cached kernel in $CACHE and apt-cache knows no linux-image-amd64 (run apt-get update)"
fi
if ! cached "$KVER" && ! can_fetch; then
  skip "kernel $KVER is not cached in $CACHE and apt-get/dpkg/depmod/xz are missing to fetch it"
fi
if [ "$MODULE_SET" = uvc ] && cached "$KVER" && [ -s "$CACHE/$KVER/modules/uvc.missing" ]; then
  skip "$(cat "$CACHE/$KVER/modules/uvc.missing"): the emulated UVC camera needs $UVC_MODULES"
fi
if [ "${1:-}" = --check ]; then
  exit 0
fi
[ $# -ge 1 ] || die "usage: run-vivid.sh --check | GUEST_BINARY [ARGS...]"
GUEST=$1; shift
[ -x "$GUEST" ] || die "$GUEST is not an executable"
EXTRA_BINS=()
read -r -a EXTRA_BINS <<<"${FOCUSD_VIVID_EXTRA_BINS:-}"
for b in "${EXTRA_BINS[@]}"; do
  [ -f "$b" ] && [ -x "$b" ] || die "FOCUSD_VIVID_EXTRA_BINS names $b, which is not an executable file"
done
EXTRA_FILES=()
read -r -a EXTRA_FILES <<<"${FOCUSD_VIVID_EXTRA_FILES:-}"
for f in "${EXTRA_FILES[@]}"; do
  [ -f "$f" ] || die "FOCUSD_VIVID_EXTRA_FILES names $f, which is not a file"
done
cached "$KVER" || fetch_kernel "$KVER"
K=$CACHE/$KVER
if [ "$MODULE_SET" = uvc ] && [ -s "$K/modules/uvc.missing" ]; then
  skip "$(cat "$K/modules/uvc.missing"): the emulated UVC camera needs $UVC_MODULES"
fi

# --- initramfs -----------------------------------------------------------------------------
W=${FOCUSD_VIVID_WORK:-$(mktemp -d /tmp/focusd-vivid-XXXXXX)}
mkdir -p "$W"
R=$W/rootfs
rm -rf "$R"
mkdir -p "$R"/{bin,dev,proc,sys,tmp,mod}
cp /bin/busybox "$R/bin/busybox"
# A dynamically linked binary runs once its libraries (and the loader) are in place.
copy_libs() {
  local lib
  for lib in $(ldd "$1" 2>/dev/null | grep -o '/[^ ]*' || true); do
    [ -e "$R$lib" ] || cp -L --parents "$lib" "$R"
  done
}
cp "$GUEST" "$R/bin/guest"
copy_libs "$GUEST"
# copy_extra VAR DIR FILE...: each FILE into $R/opt/focusd/DIR (executables with their
# libraries); two of the same name stop the harness, naming VAR.
copy_extra() {
  local var=$1 dir=$R/opt/focusd/$2 f
  shift 2
  mkdir -p "$dir"
  for f in "$@"; do
    [ ! -e "$dir/$(basename "$f")" ] || die "$var names two files called $(basename "$f")"
    cp "$f" "$dir/"
    if [ "$var" = FOCUSD_VIVID_EXTRA_BINS ]; then copy_libs "$f"; fi
  done
}
[ ${#EXTRA_BINS[@]} -eq 0 ] || copy_extra FOCUSD_VIVID_EXTRA_BINS bin "${EXTRA_BINS[@]}"
[ ${#EXTRA_FILES[@]} -eq 0 ] || copy_extra FOCUSD_VIVID_EXTRA_FILES etc "${EXTRA_FILES[@]}"
for m in $(cat "$K/modules/$ORDER"); do cp "$K/modules/$m" "$R/mod/"; done
cp "$K/modules/$ORDER" "$R/mod/order"

GUEST_ARGS=""
for a in "$@"; do GUEST_ARGS="$GUEST_ARGS '$a'"; done
cat > "$R/init" <<EOF
#!/bin/busybox sh
/bin/busybox --install -s /bin
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
mount -t tmpfs tmp /tmp
ip link set lo up 2>/dev/null || ifconfig lo 127.0.0.1 up
echo "VIVID info kernel=\$(uname -r) up_s=\$(cut -d' ' -f1 /proc/uptime)"
for m in \$(cat /mod/order); do
  if [ "\$m" = vivid.ko ]; then insmod /mod/\$m $VIVID_OPTS; else insmod /mod/\$m; fi \
    || echo "VIVID info insmod_failed=\$m"
done
if [ "$MODULE_SET" = vivid ]; then
  i=0; while [ ! -e /dev/video0 ] && [ \$i -lt 50 ]; do sleep 0.1; i=\$((i+1)); done
fi
/bin/guest /dev/video0 $GUEST_ARGS
echo "VIVID info guest_rc=\$? up_s=\$(cut -d' ' -f1 /proc/uptime)"
poweroff -f
EOF
chmod +x "$R/init"
(cd "$R" && find . | cpio -o -H newc --quiet | gzip -1) > "$W/initrd.gz"

# --- boot ----------------------------------------------------------------------------------
# KVM does not work on these machines (nested hypervisor); TCG it is.
set +e
timeout "${QEMU_TIMEOUT:-300}" qemu-system-x86_64 -accel tcg -cpu max -m 512M -smp 2 \
  -nographic -no-reboot -net none -kernel "$K/vmlinux" -initrd "$W/initrd.gz" \
  -append 'console=ttyS0 quiet panic=-1' </dev/null | tr -d '\r' | tee "$W/guest.log"
rc=${PIPESTATUS[0]}
set -e
echo "run-vivid: qemu rc=$rc, log in $W/guest.log" >&2
[ "$rc" = 0 ] || die "qemu failed or timed out (rc=$rc)"
grep -q '^VIVID done' "$W/guest.log" || die "the guest program did not finish"
