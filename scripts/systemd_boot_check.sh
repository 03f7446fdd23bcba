#!/usr/bin/env bash
# Runs satd as the systemd service it ships as, under a real systemd, on a machine whose PID 1 is
# not systemd (a CI runner, a container): systemd is booted as PID 1 of a private PID + mount
# namespace, and the unit file from systemd/satd.service, unchanged, runs the release binary there.
#
# What it checks, and prints as a table:
#   - `systemctl start satd` brings the unit up (Type=notify: READY=1 arrived) under every
#     hardening setting of the unit (the system-call filter, ProtectSystem=strict, no
#     capabilities, ProtectProc=invisible, ...);
#   - the daemon catalogues a simulated pass dropped into /srv/satd/drop, trains it and publishes
#     it into /var/lib/satd/output, with no restart and no watchdog kill;
#   - `journalctl -p err` finds the error a pass whose files vanish logs (journald's own
#     priority, not PRIORITY=6 on every line), and `-p info` finds the start;
#   - `systemd-analyze security satd` (the live unit), and a clean `systemctl stop` (SIGTERM).
#
# Needs root (unshare, mount) and systemd installed (Debian: apt-get install systemd). Nothing on
# the host is changed: inside the namespace /tmp, /run, /var/log (the journal, wtmp) and
# /usr/local/bin are fresh tmpfs mounts,
# and /etc/passwd, /etc/group, /etc/satd, /var/lib/satd and /srv/satd are bind mounts of files
# under a scratch folder (an empty /etc/satd, /var/lib/satd or /srv/satd is created on the host as
# a mount point when missing, and removed again). systemd's boot cleans /tmp: that is why the
# namespace has its own.
#
# systemd boots to basic.target only, so no other installed service (a Slurm daemon, cron) starts
# in the namespace, which shares the host's network.
#
# Writes SCRATCH_DIR/results.tsv (check, result), which tests/systemd.rs asserts on.
# Usage: cargo build --release && sudo scripts/systemd_boot_check.sh [SCRATCH_DIR]
#        (SATD_BIN=path runs another satd binary)
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$(pwd)
satd_bin=${SATD_BIN:-$repo/target/release/satd}
[ -x "$satd_bin" ] || { echo "build first: cargo build --release (or set SATD_BIN)" >&2; exit 2; }
[ "$(id -u)" = 0 ] || { echo "needs root (unshare and mount)" >&2; exit 2; }
systemd_bin=/lib/systemd/systemd
[ -x "$systemd_bin" ] || { echo "systemd is not installed ($systemd_bin)" >&2; exit 2; }

scratch=${1:-$(mktemp -d /var/tmp/satd-boot.XXXXXX)}
case "$(realpath -m "$scratch")/" in
  /tmp/*|/run/*) echo "the scratch folder must be outside /tmp and /run (the namespace mounts its own)" >&2; exit 2 ;;
esac
mkdir -p "$scratch"
uid=990
while getent passwd "$uid" >/dev/null || getent group "$uid" >/dev/null; do uid=$((uid - 1)); done

# The host-side files the namespace sees in place of the real ones.
mkdir -p "$scratch/etc-satd" "$scratch/var-lib-satd" "$scratch/srv-satd/drop" "$scratch/unit" "$scratch/bin"
cp /etc/passwd "$scratch/passwd"
cp /etc/group "$scratch/group"
echo "satd:x:$uid:$uid:satd satellite pass reconstruction:/var/lib/satd:/usr/sbin/nologin" >>"$scratch/passwd"
echo "satd:x:$uid:" >>"$scratch/group"
chown -R "$uid:$uid" "$scratch/srv-satd"
chmod 2775 "$scratch/srv-satd/drop"
cp "$satd_bin" "$scratch/bin/satd"
cp systemd/satd.service "$scratch/unit/satd.service"
# The shipped configuration with a short settle and quiet period, no presence rescan before the
# vanishing pass below fails, and training small enough for a check. The unit runs `satd run`
# with no --set, so each training key goes into the file's [train] section (the shipped file
# has them all commented out).
sed -e 's/^quiet_period_s = .*/quiet_period_s = 3.0/' -e 's/^settle_s = .*/settle_s = 0.5/' \
  -e 's/^rescan_interval_s = .*/rescan_interval_s = 3600.0/' config/satd.toml >"$scratch/etc-satd/satd.toml"
small_training=(
  "max_steps = 150" "time_budget_s = 20.0" "train_resolution = 32" "grid_resolution = 24"
  "rays_per_step = 256" "threads = 1" "sweep_search_deg = []"
)
for kv in "${small_training[@]}"; do
  sed -i "/^\[train\]/a $kv" "$scratch/etc-satd/satd.toml"
done
"$satd_bin" validate --config "$scratch/etc-satd/satd.toml" >/dev/null

created=()
for d in /etc/satd /var/lib/satd /srv/satd; do
  if [ ! -e "$d" ]; then mkdir -p "$d"; created+=("$d"); fi
done
cleanup() {
  [ -n "${pid1:-}" ] && kill -9 "$pid1" 2>/dev/null || true
  sleep 1
  for d in "${created[@]}"; do rmdir "$d" 2>/dev/null || true; done
}
trap cleanup EXIT

# Mount setup inside the namespace, then systemd as its PID 1.
cat >"$scratch/boot.sh" <<EOF
set -e
mount --make-rprivate /
mount -t tmpfs tmpfs /tmp
mount -t tmpfs tmpfs /run
mount -t tmpfs tmpfs /var/log
mkdir -p /run/systemd/system
cp "$scratch/unit/satd.service" /run/systemd/system/satd.service
mount -t tmpfs tmpfs /usr/local/bin
cp "$scratch/bin/satd" /usr/local/bin/satd
mount --bind "$scratch/passwd" /etc/passwd
mount --bind "$scratch/group" /etc/group
mount --bind "$scratch/etc-satd" /etc/satd
mount --bind "$scratch/var-lib-satd" /var/lib/satd
mount --bind "$scratch/srv-satd" /srv/satd
exec $systemd_bin --system --unit=basic.target --log-target=journal
EOF
unshare --fork --pid --mount --mount-proc bash "$scratch/boot.sh" >"$scratch/systemd.log" 2>&1 &
unshare_pid=$!
pid1=""
for _ in $(seq 1 50); do
  pid1=$(pgrep -P "$unshare_pid" -x systemd || true)
  [ -n "$pid1" ] && break
  sleep 0.2
done
[ -n "$pid1" ] || { echo "systemd did not start"; cat "$scratch/systemd.log"; exit 1; }
ns() { nsenter -t "$pid1" -m -p "$@"; }
for _ in $(seq 1 100); do
  state=$(ns systemctl is-system-running 2>/dev/null || true)
  case "$state" in running|degraded) break ;; esac
  sleep 0.3
done
echo "systemd in the namespace: $state"

row() { printf '%s\t%s\n' "$1" "$2" >>"$scratch/results.tsv"; echo "  $1: $2"; }
: >"$scratch/results.tsv"
ns systemctl daemon-reload
if ns systemctl start satd; then row "systemctl start satd" "ok"; else row "systemctl start satd" "FAILED"; fi
row "unit state after start" "$(ns systemctl show satd -p ActiveState -p SubState --value | paste -sd/)"

# A pass lands in the drop folder, written as a camera would (into a hidden name, then renamed).
sim="$scratch/sim"
"$satd_bin" simulate --preset tiny --out "$sim" --config "$scratch/etc-satd/satd.toml" >/dev/null
for f in "$sim"/*.fits; do
  install -o "$uid" -g "$uid" -m 0644 "$f" "$scratch/srv-satd/drop/.$(basename "$f").part"
  mv "$scratch/srv-satd/drop/.$(basename "$f").part" "$scratch/srv-satd/drop/$(basename "$f")"
done
published=""
for _ in $(seq 1 240); do
  # `latest` is a link to the version folder.
  published=$(ls "$scratch"/var-lib-satd/output/*/*/latest/manifest.json 2>/dev/null | head -1 || true)
  [ -n "$published" ] && break
  sleep 0.5
done
if [ -n "$published" ]; then
  row "simulated pass published" "$(dirname "${published#"$scratch/var-lib-satd/"}")"
else
  row "simulated pass published" "NOT within 120 s"
fi
row "restarts (NRestarts)" "$(ns systemctl show satd -p NRestarts --value)"
row "watchdog" "$(ns systemctl show satd -p WatchdogUSec --value)"

# A pass whose files vanish before it trains fails: an error-priority journal line.
sim2="$scratch/sim2"
"$satd_bin" simulate --preset tiny --target VANISH-1 --seed 2 --out "$sim2" --config "$scratch/etc-satd/satd.toml" >/dev/null
mkdir -p "$scratch/srv-satd/drop/v"
chown "$uid:$uid" "$scratch/srv-satd/drop/v"
for f in "$sim2"/*.fits; do install -o "$uid" -g "$uid" -m 0644 "$f" "$scratch/srv-satd/drop/v/"; done
sleep 2
rm -f "$scratch/srv-satd/drop/v/"*.fits
errors=0
for _ in $(seq 1 60); do
  errors=$(ns journalctl -u satd -p err -o cat --no-pager 2>/dev/null | grep -c . || true)
  [ "$errors" -gt 0 ] && break
  sleep 0.5
done
row "journalctl -u satd -p err lines" "$errors"
row "journalctl -u satd -p info lines with daemon_started" \
  "$(ns journalctl -u satd -p info -o cat --no-pager | grep -c '"message":"daemon_started"' || true)"
row "systemd-analyze security satd" \
  "$(ns systemd-analyze security satd --no-pager 2>/dev/null | grep -o 'Overall exposure level for satd.service: .*' | sed 's/.*: //')"
ns systemctl stop satd
row "systemctl stop (SIGTERM)" "$(ns systemctl show satd -p Result -p ActiveState --value | paste -sd/)"

echo
echo "| check | result |"
echo "|---|---|"
awk -F '\t' '{ print "| " $1 " | " $2 " |" }' "$scratch/results.tsv"
ns journalctl -u satd -o short-monotonic --no-pager >"$scratch/satd.journal" 2>/dev/null || true
echo "journal of the unit: $scratch/satd.journal"
