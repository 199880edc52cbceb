"""From a reader's raw samples to joint tracks: corrupt and outlying samples screened out, time units, units and
device offsets detected, spikes dropped, the devices resampled onto one grid (``from_raw``)."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from . import detect
from ..geom.resample import check_duration, check_rate, output_times, sample_tracks
from ..geom.rotations_np import matrix_to_quat, quat_to_matrix
from ..errors import OptionError, TrackingFormatError
from .formats import DEVICES, RawDevice, RawRecording
from .world import CONVENTIONS, UNITS, TIME_UNITS, GRID_TOL_FRAMES, convention_basis, Tracking, pose_matrix
from .offsets import Offsets, OFFSET_PRESETS, offset_preset, as_offsets, calibrate_from_tpose


@dataclass
class _Clean:
    """The usable samples of one device, sorted by time (seconds), still in file axes/units."""

    t: np.ndarray
    pos: np.ndarray
    quat: np.ndarray  # wxyz normalised
    lines: np.ndarray


def _clean_device(path: str, name: str, dev: RawDevice, tscale: float, warnings: list[str],
                  logger: bool = True, origin: float = 0.0, drop: np.ndarray | None = None) -> _Clean:
    """Valid samples of one device, sorted, deduplicated; ``logger`` data also loses zeroed and
    frozen samples (what loggers write when tracking is lost; scene objects may rest at the origin).
    ``drop``: samples already refused by ``_screen_samples`` (reported there)."""
    drop = np.zeros(len(dev.times), dtype=bool) if drop is None else drop
    with np.errstate(over="ignore", invalid="ignore"):
        t = (dev.times - origin) * tscale
        pos, quat = dev.pos, dev.quat
        norm = np.linalg.norm(quat, axis=-1)
    ok = (dev.valid & ~drop & np.isfinite(t) & np.isfinite(pos).all(-1) & np.isfinite(quat).all(-1)
          & (norm > 1e-6))
    zeroed = ok & (np.abs(pos).max(-1) == 0) & ((np.abs(quat[:, 1:]).max(-1) == 0)) & logger
    if zeroed.any():
        warnings.append(f"{name}: {int(zeroed.sum())} samples with zero position and identity/zero rotation "
                        "treated as lost tracking")
        ok &= ~zeroed
    missing = ~ok & ~drop
    nbad = int(missing.sum())
    if not ok.any():
        raise TrackingFormatError(path=path, message=f"no valid samples for {name} (all {len(t)} are missing, NaN or flagged invalid)")
    if nbad:
        warnings.append(f"{name}: {nbad} of {len(t)} samples missing/NaN/invalid ({_line_list(dev.lines[missing])})")
    idx = np.nonzero(ok)[0]
    nn = norm[idx]
    if np.median(np.abs(nn - 1.0)) > 0.01:
        warnings.append(f"{name}: quaternions are not unit length (median norm {np.median(nn):.3g}); normalised")
    back = int((np.diff(t[idx]) < 0).sum())
    if back:
        warnings.append(f"{name}: {back} timestamps go backwards; samples sorted by time")
    idx = idx[np.argsort(t[idx], kind="stable")]
    ts = t[idx]
    # equal timestamps: keep the last sample written for that time
    last = np.ones(len(idx), dtype=bool)
    last[:-1] = ts[1:] != ts[:-1]
    if (~last).any():
        warnings.append(f"{name}: {int((~last).sum())} duplicate timestamps; kept the last sample of each")
        idx = idx[last]
    # frozen samples: an exact repeat of the previous pose carries no new tracking (lost / stale pose)
    p, q = pos[idx], quat[idx] / norm[idx, None]
    same = np.zeros(len(idx), dtype=bool)
    same[1:] = (p[1:] == p[:-1]).all(-1) & (q[1:] == q[:-1]).all(-1)
    if logger and same.any():
        warnings.append(f"{name}: {int(same.sum())} samples repeat the previous pose exactly (frozen tracking); "
                        "dropped and interpolated")
        keep = ~same  # the repeats are stale copies: only the first of a run is a measurement
        idx, p, q = idx[keep], p[keep], q[keep]
    if len(idx) < 2:
        raise TrackingFormatError(path=path, message=f"fewer than 2 valid samples for {name} (found {len(idx)})")
    return _Clean(t[idx], p, q, dev.lines[idx])


# What no tracker writes (file units: 1e6 is 1 km in mm): such a sample is corrupt, not lost tracking.
_POS_LIMIT = 1e6
_QUAT_LIMIT = 1e3
_CORRUPT_MAX = (10, 0.05)  # refuse a file with more corrupt samples than max(10, 5 %) of a device's
_OUTLIER_GAP_S = 5.0  # a time this far (and 100 intervals) from the rest of the samples may be an outlier


def _line_list(lines: np.ndarray, n: int = 6) -> str:
    """'line 12' or 'lines 12, 40-45, 50, ... (+3 more)' for file line numbers."""
    ls = np.unique(np.asarray(lines, dtype=np.int64))
    if len(ls) == 0:
        return "no lines"
    if len(ls) == 1:
        return f"line {ls[0]}"
    breaks = np.nonzero(np.diff(ls) != 1)[0]
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [len(ls) - 1]])
    parts = [f"{ls[a]}" if a == b else f"{ls[a]}-{ls[b]}" for a, b in zip(starts[:n], ends[:n])]
    more = f", ... (+{len(starts) - n} more)" if len(starts) > n else ""
    return "lines " + ", ".join(parts) + more


def _time_outliers(t: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """Samples whose time lies far from the rest (a small cluster beyond a huge gap): one bad timestamp
    must not stretch a 2 s take to 10 hours. Returns a mask over ``t`` (seconds)."""
    out = np.zeros(len(t), dtype=bool)
    idx = np.nonzero(usable & np.isfinite(t))[0]
    if len(idx) < 3:
        return out
    order = idx[np.argsort(t[idx], kind="stable")]
    dt = np.diff(t[order])
    steps = dt[dt > 0]
    if not len(steps):
        return out
    cuts = np.nonzero(dt > max(_OUTLIER_GAP_S, 100 * float(np.median(steps))))[0]
    if not len(cuts):
        return out
    bounds = np.concatenate([[0], cuts + 1, [len(order)]])
    sizes = np.diff(bounds)
    for a, b, size in zip(bounds[:-1], bounds[1:], sizes):
        if size < sizes.max() and size <= max(4, 0.002 * len(order)):  # a few rows, not a second session
            out[order[a:b]] = True
    return out


def _screen_samples(rec: RawRecording, tscale: float, warnings: list[str]) -> dict[str, np.ndarray]:
    """Per device, the samples to drop before anything else looks at the data: corrupt values (inf, out of
    range) and timestamps far outside the rest of the recording. A few are dropped and interpolated with
    a warning naming their lines (one warning for devices that share the rows); many refuse the file."""
    drop, notes = {}, {}
    for d in DEVICES:
        dev = rec.devices[d]
        with np.errstate(over="ignore", invalid="ignore"):
            t = dev.times * tscale
            corrupt = dev.valid & (np.isinf(t) | np.isinf(dev.pos).any(-1) | (np.abs(dev.pos) > _POS_LIMIT).any(-1)
                                   | np.isinf(dev.quat).any(-1) | (np.abs(dev.quat) > _QUAT_LIMIT).any(-1))
        n, nc = len(t), int(corrupt.sum())
        if nc > max(_CORRUPT_MAX[0], _CORRUPT_MAX[1] * n):
            raise TrackingFormatError(f"{d}: {nc} of {n} samples hold impossible values (inf, |position| > "
                                      f"{_POS_LIMIT:g} or |quaternion component| > {_QUAT_LIMIT:g}), "
                                      f"{_line_list(dev.lines[corrupt])}; not a usable recording", path=rec.path)
        usable = dev.valid & ~corrupt & np.isfinite(dev.pos).all(-1) & np.isfinite(dev.quat).all(-1)
        late = _time_outliers(t, usable)
        for kind, mask in (("corrupt", corrupt), ("outlier", late)):
            if mask.any():
                key = (kind, dev.lines[mask].tobytes())
                notes.setdefault(key, ([], dev.lines[mask], t, mask))[0].append(d)
        drop[d] = corrupt | late
    for (kind, _), (devs, lines, t, mask) in notes.items():
        who = ", ".join(devs)
        if kind == "corrupt":
            warnings.append(f"{who}: {len(lines)} sample(s) with impossible values (inf, |position| > "
                            f"{_POS_LIMIT:g} or |quaternion component| > {_QUAT_LIMIT:g}) dropped and interpolated "
                            f"({_line_list(lines)})")
        else:
            rest = t[~mask & np.isfinite(t)]
            span = f"; the other samples span {rest.min():.6g}-{rest.max():.6g} s" if len(rest) else ""
            warnings.append(f"{who}: {len(lines)} sample(s) with a time far outside the recording dropped "
                            f"({_line_list(lines)}: t = {', '.join(f'{v:.6g}' for v in t[mask][:3])} s{span})")
    return drop


def _meta_number(rec: RawRecording, key: str) -> float | None:
    """A number from our writers' metadata header (TrackingFormatError naming it when it is not one)."""
    v = rec.meta.get(key)
    if not v:
        return None
    try:
        return float(v)
    except ValueError:
        raise TrackingFormatError(f"{key}={v[:40]!r} in the '# mmd-tracking:' header is not a number",
                                  path=rec.path) from None


_DETECT_MAX = 36_000  # samples per device the detectors look at (10 min at 60 Hz): longer files are thinned


def _for_detection(cleaned: dict[str, _Clean]) -> dict[str, _Clean]:
    """Every k-th sample of long recordings for the convention / offset detectors (their statistics do not
    need an hour of samples, and their temporaries would dominate memory); short ones unchanged."""
    step = -(-max(len(cl.t) for cl in cleaned.values()) // _DETECT_MAX)
    if step <= 1:
        return cleaned
    return {d: _Clean(cl.t[::step].copy(), cl.pos[::step].copy(), cl.quat[::step].copy(), cl.lines[::step].copy())
            for d, cl in cleaned.items()}  # copies: views would keep the full arrays alive


def _time_origin(rec: RawRecording, drop: dict[str, np.ndarray]) -> float:
    firsts = []
    for d in DEVICES:
        t = rec.devices[d].times[~drop[d]]
        t = t[np.isfinite(t)]
        if len(t):
            firsts.append(float(t.min()))
    return min(firsts) if firsts else 0.0


def _check_span(path: str, cleaned: dict[str, _Clean], time_units: str, how: str) -> None:
    """Bounds before anything is allocated by time: a plausible sample rate and at most MAX_DURATION_S."""
    hint = (f"are the times really in {time_units} ({how})? pass time_units= (mmd_convert --time-units)"
            if time_units != "frames" else f"is the frame rate right ({how})? pass frame_rate=")
    first = min(float(cleaned[d].t[0]) for d in DEVICES)
    last = max(float(cleaned[d].t[-1]) for d in DEVICES)
    check_duration(last - first, "the recording", error=TrackingFormatError, hint=hint, path=path)
    ch = cleaned["head"]
    steps = np.diff(ch.t)
    med = float(np.median(steps)) if len(steps) else 0.0
    if med > 0:
        try:
            check_rate(1.0 / med, f"the head's median sample interval of {med:.6g} s", error=TrackingFormatError,
                       path=path)
        except TrackingFormatError as e:
            raise TrackingFormatError(f"{str(e).split(': ', 1)[1]}; {hint}", path=path) from None


def _check_units(rec: RawRecording, cleaned: dict[str, _Clean], units: str, how: str, scale: float,
                 warnings: list[str]) -> None:
    """Positions in the wrong units give a giant or a doll: the hands are about 0.55 m from the head of a
    person holding controllers. Far off (beyond 0.05-5 m) with another unit fitting is an error naming the
    fix; merely unusual (outside 0.15-1.5 m) is a warning. Scene matrices only ever warn."""
    ch = cleaned["head"]
    hands = [np.linalg.norm(_nearest(cleaned[d].t, cleaned[d].pos, ch.t) - ch.pos, axis=-1) for d in ("left", "right")]
    d = float(np.median(np.concatenate(hands))) * scale
    if not d > 0 or 0.15 <= d <= 1.5:
        return
    best = min(UNITS, key=lambda u: abs(math.log(d / scale * UNITS[u] / 0.55)))
    msg = (f"with units {units!r} ({how}) the hands are a median {d:.3g} m from the head (a person holding "
           "controllers: about 0.55 m)")
    fix = f"; the positions look like {best}: pass units='{best}' (mmd_convert --units {best})" if best != units else ""
    if (d > 5.0 or d < 0.05) and fix and rec.fmt != "matrices":
        raise TrackingFormatError(msg + fix, path=rec.path)
    warnings.append(msg + (fix or "; check the recording"))


def _drop_spikes(path: str, name: str, cl: _Clean, scale: float, warnings: list[str]) -> _Clean:
    """Single samples that jump more than 1 m away and straight back (faster than 20 m/s both ways): a
    glitch, not a movement. Dropped (interpolated) with a warning naming the lines."""
    if len(cl.t) < 3:
        return cl
    p = cl.pos * scale
    a = np.linalg.norm(p[1:-1] - p[:-2], axis=-1)
    b = np.linalg.norm(p[2:] - p[1:-1], axis=-1)
    c = np.linalg.norm(p[2:] - p[:-2], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        fast = (a / (cl.t[1:-1] - cl.t[:-2]) > 20.0) & (b / (cl.t[2:] - cl.t[1:-1]) > 20.0)
    spike = (a > 1.0) & (b > 1.0) & (c < 0.25 * np.minimum(a, b)) & fast
    if not spike.any():
        return cl
    keep = np.ones(len(cl.t), dtype=bool)
    keep[1:-1] = ~spike
    warnings.append(f"{name}: {int(spike.sum())} sample(s) jump more than 1 m away and straight back (a glitch); "
                    f"dropped and interpolated ({_line_list(cl.lines[~keep])})")
    return _Clean(cl.t[keep], cl.pos[keep], cl.quat[keep], cl.lines[keep])


def _nearest(t_src: np.ndarray, vals: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(t_src, t_query), 1, len(t_src) - 1)
    left_closer = (t_query - t_src[i - 1]) < (t_src[i] - t_query)
    return vals[np.where(left_closer, i - 1, i)]


def _detect_time_units(rec: RawRecording, requested: str) -> tuple[str, str]:
    if requested != "auto":
        return requested, "given"
    if rec.meta.get("time_units") in tuple(TIME_UNITS) + ("frames",):
        return rec.meta["time_units"], "file header"
    if rec.time_units:
        return rec.time_units, f"{rec.fmt} format / column name {rec.time_key!r}" if rec.time_key else rec.fmt
    if not rec.time_key:
        return "frames", "no time column: sample index"
    t = rec.devices["head"].times
    t = t[np.isfinite(t)]
    d = np.diff(np.unique(t))
    if len(d) == 0:
        return "s", "assumed"
    dt = float(np.median(d))
    best = min(TIME_UNITS, key=lambda u: abs(math.log10(dt * TIME_UNITS[u] / 0.015)))
    return best, f"median interval {dt:g} -> {dt * TIME_UNITS[best] * 1e3:.3g} ms"


def _detect_units(hp: np.ndarray, lp: np.ndarray | None, rp: np.ndarray | None) -> tuple[str, str]:
    if lp is not None and rp is not None:
        d = float(np.median(np.concatenate([np.linalg.norm(lp - hp, axis=-1), np.linalg.norm(rp - hp, axis=-1)])))
        if d > 0:
            best = min(UNITS, key=lambda u: abs(math.log(d * UNITS[u] / 0.55)))
            return best, f"median head-hand distance {d:.4g} {best}"
    h = float(np.median(np.linalg.norm(hp, axis=-1)))
    if h > 0:
        best = min(UNITS, key=lambda u: abs(math.log(h * UNITS[u] / 1.5)))
        return best, f"median head distance from origin {h:.4g} {best} (no hands)"
    return "m", "assumed"


def _auto_offsets(rec: RawRecording, cleaned: dict[str, _Clean], convention: str, scale: float,
                  info: dict[str, Any], warnings: list[str]) -> Offsets:
    """offsets="auto": the file header, joint vs device poses, a calibration T-pose, device names,
    head-to-hand geometry, in that order (detect.choose_offsets); the choice goes into ``info``."""
    c, k = convention_basis(convention)
    ch = cleaned["head"]
    mats = {}
    for d in DEVICES:
        cl = cleaned[d]
        q = cl.quat if d == "head" else _nearest(cl.t, cl.quat, ch.t)
        p = cl.pos if d == "head" else _nearest(cl.t, cl.pos, ch.t)
        m = np.zeros((len(ch.t), 4, 4))
        m[:, :3, :3] = c @ quat_to_matrix(q) @ k
        m[:, :3, 3] = (p * scale) @ c.T
        m[:, 3, 3] = 1.0
        mats[d] = m
    rate = float(1.0 / np.median(np.diff(ch.t))) if len(ch.t) > 1 else 60.0
    header = rec.meta.get("offsets") if rec.meta.get("offsets") in OFFSET_PRESETS else None
    presets = {name: tuple(getattr(offset_preset(name), d) for d in DEVICES) for name in ("none", "quest", "index")}
    choice = detect.choose_offsets(mats["head"], mats["left"], mats["right"], rate, presets, header=header,
                                   hint=detect.name_hint(rec.path, rec.fmt))
    if choice.value == "tpose":
        raw = Tracking(times=ch.t - ch.t[0], fps=rate, source=rec.path, **mats)
        off = calibrate_from_tpose(raw, int(choice.frame), rest_layout=detect.REST_SPARSE)
        warnings.extend(off.notes)
        info["tpose_t"] = float(ch.t[int(choice.frame)])
    else:
        off = offset_preset(choice.value)
    info.update({"offsets_how": choice.how, "offsets_confidence": choice.confidence,
                 "offsets_matrices": off.to_dict()})
    if choice.confidence < 0.7:
        warnings.append(f"device offsets guessed as {off.name!r} with low confidence {choice.confidence:.2f} "
                        f"({choice.how}); pass offsets= (none, quest, index) to be sure")
    return off


_CHUNK = 1 << 12  # samples per step of the joint conversion and the resampling (bounds the temporaries)


def _joint_track(cl: _Clean, c: np.ndarray, k: np.ndarray, scale: float, offset: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Joint positions (n, 3) and wxyz quaternions (n, 4) in the Blender world of one device's samples."""
    n = len(cl.t)
    p, q = np.empty((n, 3)), np.empty((n, 4))
    for a in range(0, n, _CHUNK):
        b = min(n, a + _CHUNK)
        m = np.zeros((b - a, 4, 4))
        m[:, :3, :3] = c @ quat_to_matrix(cl.quat[a:b]) @ k
        m[:, :3, 3] = (cl.pos[a:b] * scale) @ c.T
        m[:, 3, 3] = 1.0
        m = m @ offset
        p[a:b], q[a:b] = m[:, :3, 3], matrix_to_quat(m[:, :3, :3])
    return p, q


def _assemble(path: str, cleaned: dict[str, _Clean], convention: str, scale: float, offsets: Offsets,
              fps: float | None, max_gap_s: float, warnings: list[str], info: dict[str, Any],
              file_t0: float = 0.0, consume: bool = False) -> Tracking:
    """Convert to Blender/joint poses, report gaps, resample on a common uniform grid.

    One device at a time and in chunks of ``_CHUNK`` samples, so that besides the cleaned samples and the
    result only a chunk's temporaries are alive (hour-long files); ``consume`` also empties ``cleaned``
    device by device as each is done (the caller has no further use for it)."""
    times = {d: cleaned[d].t for d in DEVICES}
    t0 = max(times[d][0] for d in DEVICES)
    t1 = min(times[d][-1] for d in DEVICES)
    if t1 <= t0:
        raise TrackingFormatError(path=path, message="the three devices are never tracked at the same time "
                      f"(head {times['head'][0]:.3f}-{times['head'][-1]:.3f} s, "
                      f"left {times['left'][0]:.3f}-{times['left'][-1]:.3f} s, "
                      f"right {times['right'][0]:.3f}-{times['right'][-1]:.3f} s)")
    if fps is None:
        dts = np.concatenate([np.diff(times[d]) for d in DEVICES])
        fps = float(1.0 / np.median(dts))
        fps = float(round(fps)) if abs(fps - round(fps)) < 0.01 * fps else fps  # 89.97 -> 90
    first = min(times[d][0] for d in DEVICES)
    last = max(times[d][-1] for d in DEVICES)
    for d in DEVICES:
        t = times[d]
        late, early = t[0] - first, last - t[-1]
        gaps = np.nonzero(np.diff(t) > max_gap_s)[0]
        for n, g in enumerate(gaps):
            if n == 10:
                warnings.append(f"{d}: ... and {len(gaps) - 10} more gaps longer than {max_gap_s:g} s")
                break
            a, b = t[g], t[g + 1]
            la, lb = int(cleaned[d].lines[g]), int(cleaned[d].lines[g + 1])
            warnings.append(f"{d}: no valid tracking for {b - a:.3f} s between t={a - t0:.3f} s and "
                            f"t={b - t0:.3f} s (file time {a + file_t0:.3f}-{b + file_t0:.3f} s, between lines "
                            f"{min(la, lb)} and {max(la, lb)}); interpolated")
        if late > max_gap_s:
            warnings.append(f"{d}: no valid tracking during the first {late:.3f} s of the file (until file time "
                            f"{t[0] + file_t0:.3f} s); the result starts there")
        if early > max_gap_s:
            warnings.append(f"{d}: no valid tracking during the last {early:.3f} s of the file (from file time "
                            f"{t[-1] + file_t0:.3f} s); the result ends there")
    grid = t0 + output_times(0.0, t1 - t0, fps, tol=GRID_TOL_FRAMES / fps)
    if len(grid) < 2:
        raise TrackingFormatError(path=path, message=f"fewer than 2 frames at {fps:g} fps in the {t1 - t0:.4f} s where all devices are tracked")
    c, k = convention_basis(convention)
    mats = {}
    for d in DEVICES:
        cl = cleaned[d]
        p, q = _joint_track(cl, c, k, scale, getattr(offsets, d))
        out = np.empty((len(grid), 4, 4))
        for a in range(0, len(grid), _CHUNK):
            qq, pp = sample_tracks(cl.t, grid[a:a + _CHUNK], q, p)
            out[a:a + _CHUNK] = pose_matrix(pp, qq)
        mats[d] = out
        del p, q, cl
        if consume:
            cleaned[d] = None  # type: ignore[assignment]
    info.update({"convention": convention, "scale": scale, "offsets": offsets.name, "time_origin_s": float(t0),
                 "source_rate_hz": float(1.0 / np.median(np.diff(times["head"])))})
    return Tracking(times=grid - t0, fps=float(fps), source=path, warnings=warnings, info=info, **mats)


def from_raw(rec: RawRecording, *, convention: str, units: str, time_units: str, offsets: Any,
             fps: float | None, max_gap_s: float, frame_rate: float | None) -> Tracking:
    path = rec.path
    warnings = list(rec.warnings)
    info: dict[str, Any] = {"format": rec.fmt}
    if fps is not None:
        check_rate(fps, "fps", error=OptionError)
    tu, how = _detect_time_units(rec, time_units)
    if tu == "frames":
        rate = frame_rate or _meta_number(rec, "frame_rate")
        if rate is None:
            rate = fps or 60.0
            warnings.append(f"time is given in frames ({how}); assumed {rate:g} frames per second "
                            "(pass frame_rate=)")
        tscale = 1.0 / check_rate(rate, "frame_rate", error=OptionError)
    elif tu in TIME_UNITS:
        tscale = TIME_UNITS[tu]
    else:
        raise OptionError(f"time_units must be one of {tuple(TIME_UNITS) + ('frames', 'auto')}, got {tu!r}")
    info["time_units"], info["time_units_how"] = tu, how
    drop = _screen_samples(rec, tscale, warnings)  # corrupt values, outlier timestamps (named by line)
    origin = _time_origin(rec, drop)
    # scene objects may legitimately hold still; a logger repeating a pose exactly has lost tracking
    cleaned = {d: _clean_device(path, d, rec.devices[d], tscale, warnings, logger=rec.fmt != "matrices",
                                origin=origin, drop=drop[d]) for d in DEVICES}
    _check_span(path, cleaned, tu, how)
    rec = replace(rec, devices={})  # only cleaned copies are used from here: a long file's raw samples go
    if units == "auto":
        if rec.meta.get("units") in UNITS:
            units, how = rec.meta["units"], "file header"
        else:
            ch = cleaned["head"]
            units, how = _detect_units(ch.pos, _nearest(cleaned["left"].t, cleaned["left"].pos, ch.t),
                                       _nearest(cleaned["right"].t, cleaned["right"].pos, ch.t))
    else:
        how = "given"
    if units not in UNITS:
        raise OptionError(f"units must be one of {tuple(UNITS)} or 'auto', got {units!r}")
    info["units"], info["units_how"] = units, how
    scale = UNITS[units]
    _check_units(rec, cleaned, units, how, scale, warnings)
    cleaned = {d: _drop_spikes(path, d, cl, scale, warnings) for d, cl in cleaned.items()}
    if convention == "auto":
        if rec.meta.get("convention") in CONVENTIONS:
            convention, how = rec.meta["convention"], "file header"
        else:
            det = _for_detection(cleaned)
            ch = det["head"]
            guess = detect.detect_convention(ch.t, ch.pos * scale, ch.quat,
                                             _nearest(det["left"].t, det["left"].pos, ch.t) * scale,
                                             _nearest(det["right"].t, det["right"].pos, ch.t) * scale,
                                             rec.default_convention, convention_basis)
            convention, how = guess.value, guess.how
            info["convention_confidence"] = guess.confidence
            if guess.confidence < 0.7:
                warnings.append(f"coordinate convention guessed as {convention!r} with low confidence "
                                f"{guess.confidence:.2f} ({how}); pass convention= to be sure")
    else:
        how = "given"
    info["convention_how"] = how
    if isinstance(offsets, str) and offsets == "auto":
        off = _auto_offsets(rec, _for_detection(cleaned), convention, scale, info, warnings)
    else:
        off = as_offsets(offsets)
        info["offsets_how"] = "given"
    if rec.meta.get("offsets") and rec.meta["offsets"] != off.name:
        warnings.append(f"the file says its poses were written with offsets {rec.meta['offsets']!r}, "
                        f"read with {off.name!r}")
    tr = _assemble(path, cleaned, convention, scale, off, fps, max_gap_s, warnings, info, origin * tscale,
                   consume=True)  # nothing below uses `cleaned`: its memory goes device by device
    if "tpose_t" in tr.info:  # the calibration T-pose as a frame of the result
        k = int(round((tr.info.pop("tpose_t") - tr.info["time_origin_s"]) * tr.fps))
        tr.info["tpose_frame"] = min(max(k, 0), tr.num_frames - 1)
    tr.info["time_origin_s"] += origin * tscale  # file time of the first frame
    return tr
