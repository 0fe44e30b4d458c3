#!/usr/bin/env bash
# Runs a command where a vcan interface exists, and exits with the command's status.
#
#   tests/vm/vcan-suite.sh [--vm | --native] -- COMMAND [ARGS...]
#   tests/vm/vcan-suite.sh --missing    prints the Debian packages this machine lacks to
#                                       run the suite (nothing if it can), and exits 0
#
# 1. If $HIL_VCAN_IFACE (default vcan0) is up here, or can be created here (root with the
#    vcan module), the command runs natively.
# 2. Otherwise (e.g. a kernel built without CONFIG_CAN) it boots a throwaway QEMU VM with
#    a Debian kernel that has vcan as a module, in software emulation (TCG), shares the
#    host's root read-only over 9p, chroots into it, creates vcan0 with iproute2 and runs
#    the command there; the guest's exit status becomes this script's.
# 3. If neither is possible it fails and says what to install. It never skips.
#
# Environment: HIL_VCAN_IFACE, HIL_VM_KERNEL (a vmlinuz), HIL_VM_MEM_MB (default 2048),
# HIL_VM_CPUS (default: host cores), HIL_VM_TIMEOUT_S (default 1800).
set -euo pipefail

iface=${HIL_VCAN_IFACE:-vcan0}
mode=auto
while [ $# -gt 0 ]; do
  case "$1" in
    --missing) mode=missing; shift; break ;;
    --vm) mode=vm; shift ;;
    --native) mode=native; shift ;;
    --) shift; break ;;
    *) echo "vcan-suite: unknown option '$1' (use --vm, --native, then -- COMMAND)" >&2; exit 2 ;;
  esac
done
[ $# -gt 0 ] || [ "$mode" = missing ] || { echo "vcan-suite: no command given after --" >&2; exit 2; }

say() { echo "vcan-suite: $*" >&2; }

native_vcan() {
  if ip link show "$iface" >/dev/null 2>&1; then
    ip link set up "$iface" 2>/dev/null || true
    return 0
  fi
  [ "$(id -u)" = 0 ] || return 1
  modprobe vcan 2>/dev/null || return 1
  ip link add dev "$iface" type vcan 2>/dev/null || return 1
  ip link set up "$iface"
}

# What the VM path needs and this machine lacks (Debian package names).
vm_missing() {
  missing=()
  command -v qemu-system-x86_64 >/dev/null || missing+=(qemu-system-x86)
  # The initramfs needs a static busybox (package busybox-static).
  busybox_bin=$(command -v busybox || true)
  if [ -z "$busybox_bin" ] || ldd "$busybox_bin" >/dev/null 2>&1; then missing+=(busybox-static); fi
  command -v cpio >/dev/null || missing+=(cpio)
  command -v modprobe >/dev/null || missing+=(kmod)
  command -v candump >/dev/null || missing+=(can-utils)
  command -v ip >/dev/null || missing+=(iproute2)
  command -v xz >/dev/null || missing+=(xz-utils)
  command -v zstd >/dev/null || missing+=(zstd)
  kernel=${HIL_VM_KERNEL:-}
  if [ -z "$kernel" ]; then
    for k in $(ls -1 /boot/vmlinuz-* 2>/dev/null | sort -V -r); do
      v=${k#/boot/vmlinuz-}
      if ls /lib/modules/"$v"/kernel/drivers/net/can/vcan.ko* >/dev/null 2>&1; then kernel=$k; break; fi
    done
  fi
  [ -n "$kernel" ] || missing+=(linux-image-amd64)
}

if [ "$mode" = missing ]; then
  # Natively, only can-utils is needed beside the interface.
  if native_vcan; then
    command -v candump >/dev/null || echo can-utils
  else
    vm_missing
    echo "${missing[*]}"
  fi
  exit 0
fi

if [ "$mode" != vm ] && native_vcan; then
  say "running natively on $iface ($(uname -r))"
  exec env HIL_VCAN_IFACE="$iface" "$@"
fi
if [ "$mode" = native ]; then
  say "no usable $iface on this kernel ($(uname -r)) and --native was given"
  exit 1
fi

# ---- the VM path ----------------------------------------------------------------------
vm_missing
if [ ${#missing[@]} -gt 0 ]; then
  say "this kernel ($(uname -r)) has no usable $iface, and the VM fallback needs: ${missing[*]}"
  say "install them with: apt-get install -y --no-install-recommends ${missing[*]}"
  exit 1
fi
kver=${kernel#/boot/vmlinuz-}

work=$(mktemp -d /tmp/hil-vm.XXXXXX)
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/initrd"/{bin,dev,proc,sys,mnt,modules} "$work/share"

# Modules for 9p over virtio, in dependency order, decompressed for busybox insmod.
i=0
for m in virtio_pci 9pnet_virtio 9p; do
  modprobe -S "$kver" --show-depends "$m" | awk '$1 == "insmod" {print $2}'
done | awk '!seen[$0]++' | while read -r ko; do
  dst="$work/initrd/modules/$(printf %02d "$i")-$(basename "${ko%.xz}")"
  dst=${dst%.zst}
  case "$ko" in
    *.xz) xz -dc "$ko" > "$dst" ;;
    *.zst) zstd -qdc "$ko" > "$dst" ;;
    *) cp "$ko" "$dst" ;;
  esac
  i=$((i + 1))
done
cp "$busybox_bin" "$work/initrd/bin/busybox"

# The command, quoted for the guest shell.
printf -v quoted '%q ' "$@"
cat > "$work/share/guest.sh" <<GUEST
#!/bin/sh
# Runs inside the VM, chrooted into the host's root (read-only, /tmp included, so a
# checkout under /tmp is visible); writable scratch space is a tmpfs on /run.
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin:${PATH}
mkdir -p /run/hil-home /run/hil-tmp
export HOME=/run/hil-home TMPDIR=/run/hil-tmp HIL_VCAN_IFACE=$iface HIL_IN_VM=1 CARGO_TERM_COLOR=never
$(env | grep -E '^(RUST_[A-Z_]*|HIL_[A-Z_]*|PROPTEST_[A-Z_]*)=' | grep -v -E '^HIL_(VCAN_IFACE|IN_VM)=' | sed 's/^/export /; s/=\(.*\)$/="\1"/')
for m in can can-raw can-bcm can-dev vcan; do modprobe \$m || { echo "guest: modprobe \$m failed"; echo 97 > $work/share/status; exit 97; }; done
ip link add dev $iface type vcan && ip link set up $iface || { echo 98 > $work/share/status; exit 98; }
echo "guest: kernel \$(uname -r), $iface up, running: $quoted"
cd "$PWD" || exit 96
$quoted
echo \$? > $work/share/status
GUEST

cat > "$work/initrd/init" <<INIT
#!/bin/busybox sh
B=/bin/busybox
\$B mount -t proc proc /proc; \$B mount -t sysfs sys /sys; \$B mount -t devtmpfs dev /dev
for m in /modules/*.ko; do \$B insmod "\$m" || echo "init: insmod \$m failed"; done
\$B mount -t 9p -o trans=virtio,version=9p2000.L,ro,msize=262144 hostroot /mnt || echo "init: cannot mount host root"
\$B mount -t proc proc /mnt/proc; \$B mount -t sysfs sys /mnt/sys; \$B mount -t devtmpfs dev /mnt/dev
\$B mount -t tmpfs run /mnt/run; \$B mkdir -p /mnt/dev/shm; \$B mount -t tmpfs shm /mnt/dev/shm
\$B mount -t 9p -o trans=virtio,version=9p2000.L,msize=262144 share /mnt$work/share || echo "init: cannot mount share"
\$B chroot /mnt /bin/sh $work/share/guest.sh
\$B sync; \$B umount /mnt$work/share 2>/dev/null
\$B poweroff -f
INIT
chmod +x "$work/initrd/init" "$work/share/guest.sh"
(cd "$work/initrd" && find . | cpio -o -H newc --quiet | gzip -1 > "$work/initrd.gz")

cpus=${HIL_VM_CPUS:-$(nproc)}
say "no $iface on this kernel ($(uname -r)); booting $kernel in QEMU (TCG, $cpus CPUs)"
set +e
timeout "${HIL_VM_TIMEOUT_S:-1800}" qemu-system-x86_64 \
  -machine q35,accel=tcg -cpu max -smp "$cpus" -m "${HIL_VM_MEM_MB:-2048}" \
  -nographic -no-reboot -nic none \
  -kernel "$kernel" -initrd "$work/initrd.gz" \
  -append "console=ttyS0 quiet loglevel=3 panic=-1 ${HIL_VM_APPEND:-}" \
  -virtfs local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap \
  -virtfs local,path="$work/share",mount_tag=share,security_model=none </dev/null
qemu_status=$?
set -e
if [ ! -s "$work/share/status" ]; then
  say "the VM ended without reporting a status (QEMU exit $qemu_status; 124 means it timed out)"
  exit 1
fi
status=$(cat "$work/share/status")
say "guest command exited with status $status"
exit "$status"
