#!/usr/bin/env bash
# Runs man-simd's tests on an emulated AVX-512 CPU, for machines without AVX-512.
#
# man-simd chooses its AVX-512 forms at run time, so on a CPU without AVX-512 the native
# tests never run them. QEMU's TCG cannot execute AVX-512; Bochs can (its Skylake-X model).
# The tests are built as one static binary and run as the only program of a Debian kernel
# booted in Bochs, its output read from the emulated serial port.
#
#   bash tests/avx512-emulated.sh [TEST FILTER ...]
#
# Installs what it needs from Debian's packages (Bochs, GRUB, xorriso, busybox) and fetches
# Debian's cloud kernel with apt; everything it builds goes under target/avx512-emulated.
# Exits 0 only when the emulated tests ran and passed. EMULATED_TIMEOUT (seconds, default
# 300) bounds the emulator's run, with a wide margin over what man-simd's tests take.
set -euo pipefail
cd "$(dirname "$0")/.."

work="$PWD/target/avx512-emulated"
timeout="${EMULATED_TIMEOUT:-300}"
mkdir -p "$work"

# bochs-term is the lightest of the front ends Bochs's package asks for (the run itself uses
# its built-in VNC display, which waits for no one).
packages=(bochs bochs-term bochsbios vgabios grub-pc-bin grub-common xorriso mtools cpio busybox-static file)
missing=()
for package in "${packages[@]}"; do
  # A removed package whose configuration files are left still has a status: ask for "installed".
  dpkg-query -W -f '${Status}' "$package" 2>/dev/null | grep -q 'install ok installed' || missing+=("$package")
done
if ((${#missing[@]})); then
  echo "installing ${missing[*]} (Debian's packages) for the emulated AVX-512 tests"
  sudo=""
  [ "$(id -u)" = 0 ] || sudo=sudo
  install() { DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >>"$work/apt.log" 2>&1; }
  # Package lists older than the registry's files fail the download: refresh them once.
  install || { $sudo apt-get update -qq >>"$work/apt.log" 2>&1 && install; } || {
    echo "could not install ${missing[*]}: see $work/apt.log" >&2
    exit 1
  }
fi

command -v bochs-bin >/dev/null || { echo "no bochs-bin after installing Bochs" >&2; exit 1; }

# Debian's cloud kernel: few drivers and LZ4-compressed, so it boots quickly under emulation
# (decompressing the generic kernel's XZ alone is slow in Bochs). It has the 8250 serial console.
kernel_package="$(apt-cache depends linux-image-cloud-amd64 | awk '/Depends: linux-image-[0-9]/ { print $2; exit }')"
[ -n "$kernel_package" ] || { echo "apt knows no linux-image-cloud-amd64" >&2; exit 1; }
kernel="$work/$kernel_package.vmlinuz"
if [ ! -s "$kernel" ]; then
  echo "fetching $kernel_package"
  download="$(mktemp -d)"
  chmod 777 "$download" # apt's own user writes the package there
  (cd "$download" && apt-get download -qq "$kernel_package" && dpkg-deb -x ./*.deb unpacked)
  cp "$download"/unpacked/boot/vmlinuz-* "$kernel.tmp" && mv "$kernel.tmp" "$kernel"
  rm -rf "$download"
fi

# The tests as one static binary (no loader or libraries in the emulated machine), built
# apart from the main target directory so that its flags do not rebuild the rest.
echo "building man-simd's tests (static)"
tests="$(RUSTFLAGS="-C target-feature=+crt-static" CARGO_TARGET_DIR="$work/cargo" \
  cargo test -p man-simd --release --target x86_64-unknown-linux-gnu --no-run --message-format=json |
  sed -n 's/.*"executable":"\([^"]*\)".*/\1/p' | tail -1)"
[ -x "$tests" ] || { echo "no test binary from cargo" >&2; exit 1; }

# The machine's only program is this init: it runs the tests with the arguments that follow
# the marker on the kernel's command line, prints their exit status and restarts the machine
# (a triple fault, with reboot=t). The pause lets the serial port drain.
image="$work/image"
rm -rf "$image" && mkdir -p "$image"/root/{bin,dev,proc,sys,tmp} "$image"/iso/boot/grub
file -L /bin/busybox | grep -q 'statically linked' || { echo "/bin/busybox is not busybox-static's" >&2; exit 1; }
cp /bin/busybox "$image/root/bin/busybox"
ln -s busybox "$image/root/bin/sh"
cp "$tests" "$image/root/tests"
cat >"$image/root/init" <<'EOF'
#!/bin/sh
/bin/busybox mount -t proc proc /proc
while [ $# -gt 0 ] && [ "$1" != "@@tests@@" ]; do shift; done
[ $# -gt 0 ] && shift
/bin/busybox grep -q avx512f /proc/cpuinfo && echo "CPU has AVX-512: yes"
/tests --test-threads=1 "$@"
echo "@@tests exit=$?@@"
/bin/busybox sleep 1
/bin/busybox reboot -f
EOF
chmod 755 "$image/root/init"
mknod -m 600 "$image/root/dev/console" c 5 1
mknod -m 666 "$image/root/dev/null" c 1 3
(cd "$image/root" && find . | LC_ALL=C sort | cpio -o -H newc -R 0:0 --quiet) | gzip -1 >"$image/iso/boot/initrd.gz"
cp "$kernel" "$image/iso/boot/vmlinuz"
for word in "$@"; do
  [[ "$word" =~ ^[A-Za-z0-9_:=.-]+$ ]] || { echo "a test filter the kernel's command line cannot carry: '$word'" >&2; exit 1; }
done
# clearcpuid: Bochs 2.7's Skylake-X gives a wrong size for the compacted XSAVE area, so the
# kernel ("XSAVE consistency problem") turns the extended state off and AVX-512 with it (no
# avx512f in /proc/cpuinfo); with the standard format it turns AVX-512 on. cryptomgr.notests
# and acpi=off halve the boot.
cat >"$image/iso/boot/grub/grub.cfg" <<EOF
set timeout=0
menuentry "man-simd tests" {
  linux /boot/vmlinuz console=ttyS0,115200 quiet clearcpuid=xsaves,xsavec cryptomgr.notests acpi=off panic=-1 reboot=t nokaslr nosmp mitigations=off -- @@tests@@ $*
  initrd /boot/initrd.gz
}
EOF
grub-mkrescue -o "$image/boot.iso" "$image/iso" >"$image/grub-mkrescue.log" 2>&1 || {
  echo "grub-mkrescue failed: see $image/grub-mkrescue.log" >&2
  exit 1
}

serial="$image/serial.log"
: >"$serial"
cat >"$image/bochsrc" <<EOF
megs: 512
cpu: model=corei7_skylake_x, count=1, ips=100000000, reset_on_triple_fault=0
romimage: file=/usr/share/bochs/BIOS-bochs-latest
vgaromimage: file=/usr/share/vgabios/vgabios.bin
display_library: rfb, options="timeout=0"
ata0: enabled=1, ioaddr1=0x1f0, ioaddr2=0x3f0, irq=14
ata0-master: type=cdrom, path=$image/boot.iso, status=inserted
boot: cdrom
clock: sync=none, time0=local
com1: enabled=1, mode=file, dev=$serial
mouse: enabled=0
speaker: enabled=0
log: $image/bochs.log
panic: action=fatal
EOF
# Debian's Bochs starts in its debugger: continue, and quit when the machine stops.
printf 'c\nquit\n' >"$image/debugger"
echo "running them on an emulated Skylake-X (Bochs)"
start=$SECONDS
bochs-bin -q -f "$image/bochsrc" -rc "$image/debugger" </dev/null >"$image/bochs.out" 2>&1 &
bochs=$!
until grep -aq -e '@@tests exit=' -e 'Kernel panic' "$serial" || ! kill -0 "$bochs" 2>/dev/null; do
  if ((SECONDS - start >= timeout)); then
    echo "the emulated tests did not finish in $timeout s" >&2
    break
  fi
  sleep 1
done
sleep 1
kill "$bochs" 2>/dev/null || true
wait "$bochs" 2>/dev/null || true

# The tests' own lines: those without the kernel's timestamps.
tr -d '\r' <"$serial" | grep -av -e '^\[ *[0-9]*\.[0-9]*\] ' -e '^@@tests exit=' || true
status="$(tr -d '\r' <"$serial" | sed -n 's/^@@tests exit=\([0-9]*\)@@$/\1/p' | head -1)"
echo "emulated AVX-512 tests: exit status ${status:-none} after $((SECONDS - start)) s (serial log $serial)"
if [ "$status" != 0 ]; then
  grep -a -e 'Kernel panic' -e 'invalid opcode' -e 'traps:' "$serial" | head -5 >&2 || true
  exit 1
fi
grep -aq 'CPU has AVX-512: yes' "$serial" || { echo "the emulated CPU showed no AVX-512 to the tests" >&2; exit 1; }
