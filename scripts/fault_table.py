#!/usr/bin/env python3
"""Fault-injection table: the faults an observatory meets, each reproduced against the release
binary with real files and real processes, with what happened, frames lost and versions published.

    cargo build --release && python3 scripts/fault_table.py [--bin target/release/satd] [--csv out.csv]

Needs only the Python standard library. Runs as any user; as root, the permission case runs the
daemon as nobody (setpriv), since root reads every file. Takes a few minutes on 2 cores.
"""

import argparse
import csv
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

FAST = [
    "train.max_steps=150", "train.time_budget_s=20", "train.train_resolution=32", "train.grid_resolution=24",
    "train.rays_per_step=256", "train.checkpoint_every=10", "train.threads=1", "group.quiet_period_s=1.0",
]


class Site:
    """A drop folder, state and output, a config file, and daemons started on them."""

    def __init__(self, root: Path, binary: str, sets=(), rescan_s=2.0):
        self.root, self.bin = root, binary
        self.drop, self.state, self.out = root / "drop", root / "state", root / "out"
        self.drop.mkdir(parents=True)
        self.config = root / "satd.toml"
        self.config.write_text(
            f'[paths]\nstate_dir = "{self.state}"\noutput_dir = "{self.out}"\n\n'
            f'[[drop]]\npath = "{self.drop}"\nmode = "watch"\n\n'
            f"[ingest]\nsettle_s = 0.3\nrescan_interval_s = {rescan_s}\n\n"
            '[daemon]\nmax_concurrent_jobs = 1\nmax_attempts = 3\nretry_backoff_s = 0.5\n\n'
            '[log]\nformat = "json"\nlevel = "info"\n'
        )
        self.sets = list(FAST) + list(sets)
        self.n = 0
        self.proc = None

    def cmd(self, *args):
        c = [self.bin, "--config", str(self.config)]
        for s in self.sets:
            c += ["--set", s]
        return c + list(args)

    def simulate(self, target, seed):
        out = self.root / f"sim-{target}-{seed}"
        run([self.bin, "simulate", "--preset", "tiny", "--seed", str(seed), "--target", target, "--out", str(out)])
        return sorted(out.glob("*.fits"))

    def start(self, env=None, wrap=()):
        self.n += 1
        self.log = self.root / f"daemon-{self.n}.log"
        e = {k: v for k, v in os.environ.items() if k not in ("SATD_CONFIG", "NOTIFY_SOCKET", "RUST_LOG")}
        e.update(env or {})
        self.proc = subprocess.Popen(list(wrap) + self.cmd("run"), stdout=open(self.log, "w"),
                                     stderr=subprocess.STDOUT, env=e)
        return self

    def events(self, name=None):
        out = []
        for line in self.log.read_text(errors="replace").splitlines():
            try:
                ev = json.loads(line)
            except ValueError:
                continue
            if name is None or ev.get("message") == name:
                out.append(ev)
        return out

    def wait(self, cond, timeout=60.0):
        t = time.time()
        while time.time() - t < timeout:
            if cond():
                return True
            if self.proc is not None and self.proc.poll() is not None and not cond():
                return cond()
            time.sleep(0.1)
        return False

    def stop(self):
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()

    def status(self):
        # A status read can meet the catalog mid-migration or a state folder not made yet (the
        # first moments of a daemon); read again briefly before calling it an error.
        for _ in range(20):
            o = run(self.cmd("status", "--json"))
            try:
                return json.loads(o.stdout)
            except ValueError:
                time.sleep(0.25)
        raise RuntimeError(f"satd status --json failed: {o.stderr.strip()}")

    def frames_of(self, target):
        return sum(p["n_frames"] for p in self.status()["passes"] if p["target"] == target)

    def versions(self, target):
        return sorted(str(v.name) for v in (self.out / target).glob("*/v*"))


def run(args):
    return subprocess.run(args, capture_output=True, text=True)


def unprivileged(site):
    """As root (who reads every file) the daemon runs as nobody, so a permission binds it."""
    if os.geteuid() != 0:
        return ()
    for d, _, files in os.walk(site.root):
        os.chmod(d, 0o777)
        for f in files:
            os.chmod(os.path.join(d, f), 0o666)
    return ("setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "--")


def drop_in(site, frames, names=None):
    for k, f in enumerate(frames):
        name = names[k] if names else f.name
        tmp = site.root / f".tmp-{name}"
        shutil.copy(f, tmp)
        os.rename(tmp, site.drop / name)


def case_time_out_of_range(site):
    a = site.simulate("SAT-A", 1)
    bad = site.root / "bad"
    bad.mkdir()
    src = bytearray(a[0].read_bytes())
    i = src.find(b"DATE-OBS=")
    card = b"DATE-OBS= '9999-12-31T23:59:60.5'".ljust(80)
    src[i:i + 80] = card
    j = src.find(b"OBJECT  =")
    src[j:j + 80] = b"OBJECT  = 'BAD-SAT'".ljust(80)
    # Without MJD-OBS, which would otherwise give the frame a usable time.
    m = src.find(b"MJD-OBS =")
    src[m:m + 80] = b"COMMENT no MJD-OBS".ljust(80)
    (bad / "leap.fits").write_bytes(bytes(src))
    site.start()
    drop_in(site, [bad / "leap.fits"])
    time.sleep(1.5)
    drop_in(site, a)
    ok = site.wait(lambda: site.events("pass_published"), 60)
    rej = [r for r in site.status()["rejected"] if r["path"].endswith("leap.fits")]
    site.stop()
    why = rej[0]["reason"] if rej else "not rejected"
    return ("frame time 9999-12-31T23:59:60.5 lands before a good pass",
            f"frame rejected ({why[:70]}...); the good pass {'published' if ok else 'did NOT publish'}",
            8 - site.frames_of("SAT-A"), len(site.versions("SAT-A")))


def case_stalled_writer(site):
    a = site.simulate("SAT-A", 1)
    site.start()
    data = a[0].read_bytes()
    dest = site.drop / a[0].name
    f = open(dest, "wb")
    f.write(data[: len(data) // 2])
    f.flush()
    stalled = site.wait(lambda: site.events("file_rejected_in_place"), 20)
    moved = not dest.exists()
    f.write(data[len(data) // 2:])
    f.close()
    drop_in(site, a[1:])
    ok = site.wait(lambda: site.events("pass_published"), 60)
    site.stop()
    return ("writer stalls 8 s (> 20 x settle) mid-file, then finishes",
            f"{'recorded in place' if stalled else 'no record'}, {'MOVED' if moved else 'not moved'}; "
            f"read once complete; pass {'published' if ok else 'not published'}",
            8 - site.frames_of("SAT-A"), len(site.versions("SAT-A")))


def case_crash(site, point, what):
    a = site.simulate("SAT-A", 1)
    if point.startswith("decoding"):
        for f in a:
            shutil.copy(f, site.drop / f.name)
    site.start(env={"SATD_CRASH_AT": point})
    if not point.startswith("decoding"):
        drop_in(site, a)
    site.proc.wait(120)
    exits = [site.proc.returncode]
    restarts = 0
    # A one-off crash: the restarts run without it.
    while restarts < 3:
        restarts += 1
        site.start()
        done = site.wait(lambda: site.events("pass_published") or site.events("pass_unchanged")
                         or site.proc.poll() is not None, 90)
        if site.proc.poll() is None:
            break
        exits.append(site.proc.returncode)
    time.sleep(1)
    site.stop()
    return (what, f"aborted (exit {exits[0]}); {restarts} restart(s) later: "
                  f"{'published' if site.events('pass_published') else 'recorded' if site.events('pass_unchanged') else 'NOT published'}"
                  f"{', latest recovered' if site.events('latest_recovered') else ''}",
            8 - site.frames_of("SAT-A"), len(site.versions("SAT-A")))


def case_kill9_training(site):
    """A real SIGKILL (not an abort point) in the middle of training, then a restart."""
    a = site.simulate("SAT-A", 1)
    site.sets += ["train.max_steps=3000", "train.time_budget_s=60"]
    site.start()
    drop_in(site, a)
    ckpt = site.state / "checkpoints"
    site.wait(lambda: ckpt.is_dir() and any(not p.name.startswith(".") for p in ckpt.iterdir()), 60)
    site.proc.kill()
    site.proc.wait(10)
    site.start()
    ok = site.wait(lambda: site.events("pass_published"), 120)
    resumed = ok and (site.events("pass_published")[0].get("resumed_from_step") or 0) > 0
    time.sleep(1)
    site.stop()
    return ("kill -9 mid-training",
            f"restart {'resumed from its checkpoint and published' if resumed else 'published' if ok else 'did NOT publish'}",
            8 - site.frames_of("SAT-A"), len(site.versions("SAT-A")))


def case_inputs_change(site):
    """Before processing, one input is deleted and one renamed; after publishing, one renamed."""
    a = site.simulate("SAT-A", 1)
    site.sets = [x for x in site.sets if not x.startswith("group.quiet")] + ["group.quiet_period_s=10"]
    site.start()
    drop_in(site, a)
    site.wait(lambda: site.frames_of("SAT-A") == 8, 30)
    (site.drop / a[3].name).unlink()
    os.rename(site.drop / a[6].name, site.drop / "renamed.fits")
    ok = site.wait(lambda: site.events("pass_published"), 90)
    os.rename(site.drop / a[0].name, site.drop / "renamed-after.fits")
    time.sleep(6)
    site.stop()
    vanished = len(site.events("file_vanished"))
    manifests = sorted(site.out.glob("SAT-A/*/v1/manifest.json"))
    inputs = len(json.loads(manifests[0].read_text())["inputs"]) if manifests else 0
    return ("an input deleted and one renamed before processing; one renamed after publishing",
            f"{vanished} file forgotten as vanished, the renamed one kept; "
            f"{'published' if ok else 'NOT published'} with {inputs} inputs (7 there); "
            f"the late rename published nothing",
            7 - site.frames_of("SAT-A"), len(site.versions("SAT-A")))


def case_poison_decoder(site):
    a = site.simulate("SAT-A", 1)
    p = site.simulate("SAT-P", 2)[0]
    for f in a:
        shutil.copy(f, site.drop / f.name)
    shutil.copy(p, site.drop / "poison.fits")
    env = {"SATD_CRASH_AT": "decoding:poison.fits"}
    crashes = 0
    for _ in range(4):
        site.start(env=env)
        if site.wait(lambda: site.proc.poll() is not None or site.events("file_quarantined"), 30) and site.proc.poll() is not None:
            crashes += 1
            continue
        break
    site.wait(lambda: site.frames_of("SAT-A") == 8, 30)
    up = site.proc.poll() is None
    site.stop()
    return ("a file that aborts the decoder at every read",
            f"{crashes} crashes, then quarantined unread; daemon {'stays up' if up else 'DOWN'}",
            8 - site.frames_of("SAT-A"), len(site.versions("SAT-A")))


def case_unreadable_output(site):
    a = site.simulate("SAT-A", 1)
    locked = site.out / "SAT-X" / "SAT-X-20260101T000000Z"
    (locked / "v1").mkdir(parents=True)
    wrap = unprivileged(site)
    os.chmod(locked, 0)
    site.start(wrap=wrap)
    err = site.wait(lambda: site.events("output_folder_unreadable"), 15)
    drop_in(site, a)
    ok = site.wait(lambda: site.events("pass_published"), 60)
    site.stop()
    os.chmod(locked, 0o755)
    return ("one pass folder in the output tree unreadable at start",
            f"{'error logged, ' if err else ''}daemon {'serves the rest' if ok else 'FAILED'}",
            8 - site.frames_of("SAT-A"), len(site.versions("SAT-A")))


def case_drop_recreated(site):
    a = site.simulate("SAT-A", 1)
    site.start()
    time.sleep(1)
    shutil.rmtree(site.drop)
    site.wait(lambda: site.events("drop_folder_missing"), 10)
    site.drop.mkdir()
    site.wait(lambda: site.events("drop_folder_watched_again"), 10)
    t = time.time()
    drop_in(site, a)
    ok = site.wait(lambda: site.frames_of("SAT-A") == 8, 30)
    dt = time.time() - t
    site.stop()
    return ("drop folder deleted and made again (rescan every hour)",
            f"watched again; 8 frames in {dt:.1f} s" if ok else "files NOT seen",
            8 - site.frames_of("SAT-A"), 0)


def case_names(site):
    a = site.simulate("SAT-A", 1)
    site.start()
    (site.drop / "n1").mkdir()
    (site.drop / "n2").mkdir()
    for k, f in enumerate(a[:7]):
        d = site.drop / ("n1" if k < 4 else "n2")
        tmp = site.root / f".t{k}"
        shutil.copy(f, tmp)
        os.rename(tmp, d / f"img_{k % 4}.fits")
    long = "L" * 245 + ".fits"
    shutil.copy(a[7], site.root / long)
    os.rename(site.root / long, site.drop / "n1" / long)
    ok = site.wait(lambda: site.events("pass_published"), 60)
    pngs = list((site.out / "SAT-A").glob("*/v1/frames/*.png"))
    site.stop()
    return ("same names in two folders + a 245-character name",
            f"{'published' if ok else 'NOT published'}, {len(pngs)} distinct frame PNGs",
            8 - site.frames_of("SAT-A"), len(site.versions("SAT-A")))


def case_link_out(site):
    a = site.simulate("SAT-A", 1)
    private = site.simulate("PRIVATE", 2)[0]
    site.start()
    os.symlink(private, site.drop / "elsewhere.fits")
    drop_in(site, a)
    ok = site.wait(lambda: site.frames_of("SAT-A") == 8, 30)
    time.sleep(1)
    leaked = site.frames_of("PRIVATE")
    site.stop()
    return ("a link in the drop folder to a file outside it",
            f"{'refused' if leaked == 0 else 'CATALOGUED'}; the pass {'complete' if ok else 'incomplete'}",
            8 - site.frames_of("SAT-A"), 0)


def peak_rss_mib(site, file: Path):
    """`satd ingest` of one file into a fresh state folder: peak RSS (MiB), output, catalog size."""
    d = site.root / f"in-{file.name}"
    d.mkdir()
    for f in site.root.glob(file.name + "*"):
        shutil.copy(f, d / f.name)
    state = site.root / f"state-{file.name}"
    o = run(["/usr/bin/time", "-f", "%M", site.bin, "--config", str(site.config), "--state-dir", str(state),
             "ingest", str(d)])
    rss = int(o.stderr.strip().splitlines()[-1]) / 1024
    catalog = state / "catalog.sqlite"
    return rss, o, (catalog.stat().st_size / 2**20 if catalog.exists() else 0.0)


def case_poison_files(site):
    import gzip
    import struct
    rows = []

    def header(cards):
        b = b"".join(c.ljust(80).encode() for c in cards) + b"END".ljust(80)
        return b + b" " * ((-len(b)) % 2880)

    bomb = site.root / "bomb.fits.gz"
    with gzip.open(bomb, "wb", compresslevel=9) as f:
        f.write(header(["SIMPLE  =                    T", "BITPIX  =                   16", "NAXIS   =                    2",
                        "NAXIS1  =                32768", "NAXIS2  =                16384", "OBJECT  = 'BOMB'",
                        "DATE-OBS= '2026-01-01T00:00:00'"]))
        z = bytes(1 << 24)
        for _ in range(64):
            f.write(z)
    cards = ["SIMPLE  =                    T", "BITPIX  =                   16", "NAXIS   =                    3",
             "NAXIS1  =                    1", "NAXIS2  =                    1", "NAXIS3  =                 5000",
             "OBJECT  = 'CUBE'", "DATE-OBS= '2026-01-01T00:00:00'"]
    cards += [f"K{i:07d}= 'a card of a long header, carried by every plane'" for i in range(1000)]
    data = struct.pack(">5000h", *range(5000))
    cube = site.root / "cube.fits"
    cube.write_bytes(header(cards) + data + bytes((-len(data)) % 2880))
    n = 100000
    ser = site.root / "tiny.ser"
    hdr = (b"LUCAM-RECORDER" + struct.pack("<iiiiiii", 0, 0, 0, 1, 1, 16, n) + b"OBSERVER".ljust(40)
           + b"INSTR".ljust(40) + b"TELESCOPE".ljust(40) + struct.pack("<qq", 0, 0))
    ser.write_bytes(hdr + bytes(2 * n))
    (site.root / "tiny.ser.toml").write_text('target = "SERBOMB"\n')
    for f, what in [(bomb, "1 MB .fits.gz inflating to 1 GiB"), (cube, "95 KB FITS cube 1x1x5000, 1000 cards"),
                    (ser, "200 KB SER of 100 000 1x1 frames")]:
        rss, o, catalog = peak_rss_mib(site, f)
        verdict = "rejected, naming its limit" if o.returncode == 3 else "accepted"
        rows.append((what, f"{verdict}; peak RSS {rss:.0f} MiB; catalog {catalog:.1f} MiB", 0, 0))
    return rows


def case_watchdog(site):
    """The longest gap between WATCHDOG=1 notifications while 10 000 files land at once."""
    sock_path = site.root / "notify.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(sock_path))
    s.settimeout(0.5)
    beats, stop = [], threading.Event()

    def reader():
        while not stop.is_set():
            try:
                msg = s.recv(4096).decode(errors="replace")
            except socket.timeout:
                continue
            if "WATCHDOG=1" in msg:
                beats.append(time.time())

    th = threading.Thread(target=reader)
    th.start()
    src = site.simulate("MANY", 1)[0].read_bytes()
    staging = site.root / "many"
    staging.mkdir()
    i = src.find(b"DATE-OBS=")
    for k in range(10000):
        b = bytearray(src)
        stamp = f"DATE-OBS= '2026-03-14T{2 + k // 3600:02d}:{(k // 60) % 60:02d}:{k % 60:02d}'".ljust(80).encode()
        b[i:i + 80] = stamp
        (staging / f"f{k:05d}.fits").write_bytes(bytes(b))
    site.sets = [x for x in site.sets if not x.startswith("group.quiet")] + ["group.quiet_period_s=3600"]
    site.start(env={"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "2000000"})
    time.sleep(2)
    t0 = time.time()
    os.rename(staging, site.drop / "many")
    site.wait(lambda: site.frames_of("MANY") >= 10000, 300)
    took = time.time() - t0
    site.stop()
    stop.set()
    th.join()
    during = [b for b in beats if b >= t0 - 1]
    gaps = [b2 - b1 for b1, b2 in zip(during, during[1:])]
    return [("10 000 files land at once (watchdog 2 s)",
             f"all catalogued in {took:.0f} s; longest watchdog gap {max(gaps) if gaps else float('nan'):.2f} s",
             10000 - site.frames_of("MANY"), 0)]


def retried_then_recovered(site, recover, case, once):
    """The row of a transient fault on one of 8 frames: a retry is scheduled, the other 7 are
    catalogued, nothing is quarantined; `recover()` ends the fault and the 8th must follow."""
    retried = site.wait(lambda: site.events("ingest_retry_scheduled"), 20)
    site.wait(lambda: site.frames_of("SAT-A") == 7, 20)
    quarantined = bool(site.events("file_quarantined"))
    recover()
    ok = site.wait(lambda: site.frames_of("SAT-A") == 8, 40)
    site.stop()
    return (case,
            f"{'retried' if retried else 'NOT retried'}, {'QUARANTINED' if quarantined else 'never moved'}; "
            f"{f'catalogued once {once}' if ok else 'NOT catalogued'}",
            8 - site.frames_of("SAT-A"), 0)


def case_unreadable_file(site):
    a = site.simulate("SAT-A", 1)
    wrap = unprivileged(site)
    site.start(wrap=wrap)
    staged = site.root / f".locked-{a[0].name}"
    shutil.copy(a[0], staged)
    os.chmod(staged, 0)
    os.rename(staged, site.drop / a[0].name)
    drop_in(site, a[1:])
    return retried_then_recovered(site, lambda: os.chmod(site.drop / a[0].name, 0o644),
                                  "a frame unreadable (EACCES) when it lands, readable later", "readable")


def case_eio(site):
    a = site.simulate("SAT-A", 1)
    shim = site.root / "eio_shim.so"
    source = Path(__file__).resolve().parent.parent / "tests/fixtures/eio_shim.c"
    run(["cc", "-shared", "-fPIC", "-O2", "-o", str(shim), str(source), "-ldl"])
    flag = site.root / "disk-failing"
    flag.write_text("")
    site.start(env={"LD_PRELOAD": str(shim), "SATD_EIO_NAME": a[0].name, "SATD_EIO_FLAG": str(flag)})
    drop_in(site, a)
    return retried_then_recovered(site, flag.unlink, "every read of a frame fails with EIO, then the disk recovers",
                                  "reads work")


def case_cross_fs_quarantine(site):
    """The state folder (and its quarantine) on tmpfs, the drop on the disk: a bad file stays."""
    shm = Path(tempfile.mkdtemp(dir="/dev/shm"))
    try:
        if os.stat(shm).st_dev == os.stat(site.drop).st_dev:
            return ("quarantine on another filesystem than the drop", "not run: /dev/shm is the drop's filesystem", 0, 0)
        site.sets.append(f'paths.state_dir="{shm}"')
        site.state = shm
        a = site.simulate("SAT-A", 1)
        site.start()
        bad = site.root / ".bad.fits"
        bad.write_bytes(b"SIMPLE  = not a FITS file" + b" " * 3000)
        os.rename(bad, site.drop / "bad.fits")
        drop_in(site, a)
        ok = site.wait(lambda: site.frames_of("SAT-A") == 8, 30)
        site.wait(lambda: site.events("file_rejected_in_place") or site.events("file_quarantined"), 10)
        in_place = (site.drop / "bad.fits").exists()
        moved = any(shm.rglob("bad.fits"))
        site.stop()
        return ("a bad file when the quarantine is on another filesystem",
                f"{'recorded in place, left in the drop' if in_place and not moved else 'MOVED or lost'}; "
                f"the pass {'complete' if ok else 'incomplete'}",
                8 - site.frames_of("SAT-A"), 0)
    finally:
        shutil.rmtree(shm, ignore_errors=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=str(Path(__file__).resolve().parent.parent / "target/release/satd"))
    ap.add_argument("--csv")
    ap.add_argument("--only", type=int, nargs="*", help="run only these cases (0-based, in table order)")
    args = ap.parse_args()
    cases = [
        lambda s: [case_time_out_of_range(s)],
        lambda s: [case_stalled_writer(s)],
        lambda s: [case_crash(s, "decoding:frame_003.fits", "kill -9 (abort) while decoding a batch")],
        lambda s: [case_crash(s, "frames_recorded", "crash right after an intake batch commits")],
        lambda s: [case_kill9_training(s)],
        lambda s: [case_inputs_change(s)],
        lambda s: [case_poison_decoder(s)],
        lambda s: [case_crash(s, "staging_synced", "crash after the version is synced, before its rename")],
        lambda s: [case_crash(s, "version_renamed", "crash after the rename, before `latest` moves")],
        lambda s: [case_unreadable_output(s)],
        lambda s: [case_drop_recreated(Site(s.root / "r", s.bin, rescan_s=3600.0))],
        lambda s: [case_names(s)],
        lambda s: [case_link_out(s)],
        lambda s: [case_unreadable_file(s)],
        lambda s: [case_eio(s)],
        lambda s: [case_cross_fs_quarantine(s)],
        case_poison_files,
        case_watchdog,
    ]
    rows = []
    for k, make in enumerate(cases):
        if args.only is not None and k not in args.only:
            continue
        with tempfile.TemporaryDirectory() as tmp:
            site = Site(Path(tmp), args.bin)
            try:
                rows.extend(make(site))
            finally:
                site.stop()
                for d, _, _ in os.walk(tmp):
                    os.chmod(d, 0o755)
        print(f"| {rows[-1][0]} | {rows[-1][1]} | {rows[-1][2]} | {rows[-1][3]} |", file=sys.stderr, flush=True)
    sec = run(["systemd-analyze", "security", "--offline=yes", "--no-pager",
               str(Path(__file__).resolve().parent.parent / "systemd/satd.service")])
    score = [l for l in sec.stdout.splitlines() if "Overall exposure" in l]
    print("| case | what happened | frames lost | versions published |")
    print("|---|---|---:|---:|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} |")
    print(f"\nsystemd-analyze security: {score[0].split(':', 1)[1].strip() if score else 'not available'}")
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["case", "what happened", "frames lost", "versions published"])
            w.writerows(rows)


if __name__ == "__main__":
    main()
