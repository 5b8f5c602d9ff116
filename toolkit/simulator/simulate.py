"""Synthetic scenes with ground truth, in the ECD / DAVIS240C layout.

``simulate(config)`` renders the room along the trajectory at ``fps_render``, feeds every
frame to the event sensor (:mod:`toolkit.simulator.esim`) and forms intensity-camera frames
at ``aps_fps`` by averaging the render frames inside each exposure (motion blur) with the
preset's gain and noise. ``write_scene`` writes::

    events.txt       t x y p (seconds, polarity 0/1: ECD)    events.npz  the same, for speed
    images.txt       t images/frame_XXXXXXXX.png             images/     8-bit frames
    groundtruth.txt  t px py pz qx qy qz qw (world_from_cam, at the render rate)
    calib.txt        fx fy cx cy k1 k2 p1 p2 k3 (OpenCV pixel centres; the lens's distortion)
    scene.yaml       every setting, the seed, the sensor size and the fiducial markers
    masks.txt, masks/  (people preset) face masks of each frame

Deterministic for a given seed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from runtime.calibration import Calibration, distorted_rays
from runtime.errors import EvtoolError
from runtime.geometry import intrinsics_matrix, rotmat_to_quat
from runtime.io import Recording, write_events
from runtime.io.scene import SCENE_MARKER
from runtime.outputs import replace_on_success
from runtime.progress import progress
from toolkit.config import from_preset
from toolkit.simulator.esim import EventSensor, SensorModel
from toolkit.simulator.people import FACE_SETS, draw_faces, load_face_set, make_people
from toolkit.simulator.scene import Quad, Room, checkerboard_quad, pixel_rays
from toolkit.simulator.trajectory import BoardSweep, BoardSweepSpec, Trajectory, TrajectorySpec

SCENE_KIND = "scene"  # the kind in a simulated scene's output marker (runtime.outputs)

FORMAT_VERSION = 1


@dataclass(frozen=True)
class SimConfig:
    preset: str = "room"
    seed: int = 0
    duration_s: float = 6.0
    width: int = 240
    height: int = 180
    fps_render: float = 200.0
    aps_fps: float = 20.0
    exposure_ms: float = 5.0
    illumination: float = 1.0  # scene radiance scale seen by both sensors
    aps_gain: float = 1.0
    aps_noise: float = 0.004  # std of additive read noise on APS frames
    # "photon": the APS as a sensor (see _aps_photon_frame): auto-exposure up to the frame
    # period, then analog gain, shot noise of the collected electrons, read noise, saturation
    aps_model: str = "additive"
    aps_full_well_e: float = 20000.0
    aps_dynamic_range_db: float = 51.0  # DAVIS240C APS (Brandli et al., JSSC 2014)
    aps_max_exposure: float = 0.95  # of the frame period (readout takes the rest)
    # > 0: the room is lit by one shaded lamp of this many lumens and nothing else (its direct
    # light with shadows and its indirect light, scene.Room.light); the APS then meters each
    # frame (average metering) instead of the light level
    lamp_flux_lm: float = 0.0
    lamp_half_angle_deg: float = 40.0
    full_light_lux: float = 300.0  # the illuminance that illumination 1 stands for
    speed: float = 1.0
    faces: int = 0
    # the faces' look: "drawn" (features drawn on a disc), "real" (real face photographs,
    # toolkit/simulator/faces/) or a folder of face images (people.py)
    face_set: str = "drawn"
    room_size: tuple[float, float, float] = (6.0, 5.0, 3.0)
    sensor: SensorModel = field(default_factory=SensorModel)
    # a lens: OpenCV's k1 k2 p1 p2 k3 (the renders go through its distorted rays) and the
    # principal point's offset from the sensor's centre, px
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    principal_offset: tuple[float, float] = (0.0, 0.0)
    # > (0, 0): a checkerboard of this many inner corners (columns, rows) on the north wall and
    # a camera waved before it (trajectory.BoardSweep) instead of the room's sweep
    board: tuple[int, int] = (0, 0)
    board_square_m: float = 0.045
    supersample: int = 1  # render at this many times the resolution and average (anti-aliasing)

    @property
    def focal(self) -> float:
        return 200.0 * self.width / 240.0  # DAVIS240C-like field of view

    @property
    def intrinsics(self) -> np.ndarray:
        return intrinsics_matrix(self.focal, self.focal, (self.width - 1) / 2 + self.principal_offset[0],
                                 (self.height - 1) / 2 + self.principal_offset[1])

    @property
    def calibration(self) -> Calibration:
        """The simulated camera's true intrinsics and distortion."""
        k = self.intrinsics
        return Calibration(self.width, self.height, k[0, 0], k[1, 1], k[0, 2], k[1, 2],
                           tuple(float(v) for v in self.distortion))  # type: ignore[arg-type]


# The event sensor of the low-light presets (docs/simulator.md "The event camera's own
# low-light physics"): a photoreceptor whose bandwidth follows the light, 3 kHz under 1 klux of
# scene light (DVS128: Lichtsteiner et al., JSSC 2008), i.e. 900 Hz for the white of a 300 lux
# room (full light), and v2e's low-light ("noisy") noise: 5 Hz/pixel of shot-noise events in the
# dark, 0.1 Hz/pixel of leak-like background activity (Hu, Liu, Delbruck, CVPRW 2021)
DVS128_BANDWIDTH_HZ_PER_LUX = 3000.0 / 1000.0
LOW_LIGHT_DVS = SensorModel(
    contrast=0.25, contrast_spread=0.05, noise_rate_hz=0.1, hot_pixels=6, shot_noise_hz=5.0,
    bandwidth_hz=DVS128_BANDWIDTH_HZ_PER_LUX * SimConfig.full_light_lux)  # 900 Hz

PRESETS: dict[str, SimConfig] = {
    "room": SimConfig(preset="room"),
    "fast": SimConfig(preset="fast", speed=3.0, fps_render=500.0, exposure_ms=40.0),
    # a tenth of the room's light; the APS meters it as a camera does (aps_model "photon": the
    # 5 ms exposure of the room becomes min(50 ms, 0.95 frame period) = 47.5 ms, gain 1.05)
    "dark": SimConfig(preset="dark", illumination=0.1, aps_model="photon", sensor=LOW_LIGHT_DVS),
    "people": SimConfig(preset="people", faces=2),
    # the people preset with real face photographs (what the sensor filter is audited on)
    "people-real": SimConfig(preset="people-real", faces=2, face_set="real"),
    # low light that is dark and uneven (the paper's hdr_* scenes): a reading lamp (800 lm, a
    # 60 W bulb, in a 40° shade) is the room's only light; ~80% of its surfaces get only the
    # indirect ~6 lux (2% of full light), the lamp's patch up to a few hundred; the low-light
    # DVS with a 120 dB DVS's log floor (0.1 lux of the 300: docs/simulator.md)
    "hdr": SimConfig(preset="hdr", lamp_flux_lm=800.0, aps_model="photon",
                     sensor=dataclasses.replace(LOW_LIGHT_DVS, log_eps=3e-4)),
    # a calibration recording: a 9x6 checkerboard (4.5 cm squares) waved before a camera whose
    # lens has barrel distortion and an off-centre principal point (what `evtool calibrate`
    # must recover: calib.txt holds the truth); rendered at 2x and averaged, as a lens does
    "board": SimConfig(preset="board", duration_s=20.0, board=(9, 6), supersample=2,
                       distortion=(-0.2, 0.05, 0.0008, -0.0005, 0.0), principal_offset=(3.0, -2.0)),
}


def preset_config(name: str, **overrides: Any) -> SimConfig:
    """The named preset with ``overrides`` (checked against :class:`SimConfig`'s fields)."""
    c = from_preset(PRESETS, name, overrides, "simulator")
    if c.width < 16 or c.height < 16:
        raise EvtoolError(f"sensor size {c.width}x{c.height} too small (min 16x16)")
    if c.duration_s <= 0 or c.fps_render <= 0 or c.aps_fps <= 0:
        raise EvtoolError("duration, render rate and frame rate must be positive")
    if c.lamp_flux_lm < 0 or not 0 < c.lamp_half_angle_deg < 90 or c.full_light_lux <= 0:
        raise EvtoolError("lamp flux must be >= 0, its half angle in (0, 90) degrees and "
                          "full light's illuminance positive")
    if c.face_set not in FACE_SETS and not Path(c.face_set).is_dir():
        raise EvtoolError(f"face set {c.face_set!r}: expected {', '.join(FACE_SETS)} or a folder of "
                          "face images")
    if len(c.board) != 2 or min(c.board) < 0 or (max(c.board) > 0 and min(c.board) < 2):
        raise EvtoolError(f"board: columns x rows of inner corners, each >= 2, got {c.board}")
    if c.supersample < 1 or c.board_square_m <= 0:
        raise EvtoolError("supersample must be >= 1 and the board's squares positive")
    if c.supersample > 1 and c.faces:
        raise EvtoolError("faces are drawn at the sensor's resolution: supersample 1 with faces")
    if not 0 < c.illumination <= 1:
        raise EvtoolError(f"illumination must be in (0, 1] of full light, got {c.illumination:g}")
    return c


@dataclass
class SimResult:
    config: SimConfig
    events: Recording
    frame_times_us: np.ndarray  # [F]
    frames: np.ndarray  # [F, H, W] uint8, intensity camera (blur/noise as the preset says)
    sharp: np.ndarray  # [F, H, W] float32 in [0, 1], the sharp scene at the frame time
    masks: np.ndarray | None  # [F, H, W] uint8 face masks (people preset)
    exposure_ms: np.ndarray  # [F] each frame's exposure and analog gain (the APS's metering)
    gain: np.ndarray  # [F]
    pose_times_us: np.ndarray  # [P]
    positions: np.ndarray  # [P, 3] world_from_cam centre
    quats: np.ndarray  # [P, 4] world_from_cam rotation (qx, qy, qz, qw)
    markers: np.ndarray  # [M, 3] world points of the fiducials


def simulate(config: SimConfig, *, show_progress: bool | None = None) -> SimResult:
    """Run the simulator in memory."""
    c = config
    rng = np.random.default_rng(c.seed)
    board = _board(c)
    room = Room(c.room_size, seed=c.seed, extra=() if board is None else (board[0],))
    metered = c.lamp_flux_lm > 0  # the APS meters each frame (uneven light)
    if metered:
        room.light(room.place_lamp(np.random.default_rng(c.seed + 3), c.lamp_flux_lm,
                                   c.lamp_half_angle_deg), c.full_light_lux)
        albedo = room.mean_albedo()
    traj: Trajectory | BoardSweep = (Trajectory(c.room_size, TrajectorySpec(speed=c.speed), c.seed)
                                     if board is None else board[1])
    k = c.intrinsics
    ss = c.supersample
    # the renderer's camera: the sensor's, or ``ss`` times finer (pixel centres kept aligned)
    k_r = k if ss == 1 else intrinsics_matrix(ss * k[0, 0], ss * k[1, 1], ss * k[0, 2] + (ss - 1) / 2,
                                              ss * k[1, 2] + (ss - 1) / 2)
    w_r, h_r = ss * c.width, ss * c.height
    rays = (pixel_rays(k_r, w_r, h_r) if not any(c.distortion) else distorted_rays(Calibration(
        w_r, h_r, k_r[0, 0], k_r[1, 1], k_r[0, 2], k_r[1, 2], c.distortion)).astype(np.float32))
    sensor = EventSensor(c.width, c.height, c.sensor, np.random.default_rng(c.seed + 1))
    faces = make_people(c.faces, traj.world_from_cam, c.duration_s, c.room_size,
                        np.random.default_rng(c.seed + 2))
    photos = load_face_set(c.face_set) if faces else []
    if photos:  # which photograph each person shows (its own stream: drawn scenes unchanged)
        pick = np.random.default_rng(c.seed + 3).permutation(max(len(photos), len(faces)))
        faces = [dataclasses.replace(p, texture=int(i)) for p, i in zip(faces, pick, strict=False)]
    n_render = int(round(c.duration_s * c.fps_render)) + 1
    render_t = np.arange(n_render) / c.fps_render  # seconds
    step = max(1, int(round(c.fps_render / c.aps_fps)))
    # the longest exposure any frame takes: the window of render frames each frame keeps
    exposure_ms, gain = aps_exposure(c, 1e-9 if metered else None)
    half_exp = max(0, int(round(exposure_ms * 1e-3 * c.fps_render / 2)))
    aps_idx = np.arange(half_exp, n_render - half_exp, step)
    aps_slot = {int(i): j for j, i in enumerate(aps_idx)}
    frames = np.zeros((len(aps_idx), c.height, c.width), np.uint8)
    sharp = np.zeros((len(aps_idx), c.height, c.width), np.float32)
    masks = np.zeros_like(frames) if faces else None
    exposures = np.full(len(aps_idx), exposure_ms)
    gains = np.full(len(aps_idx), gain)
    exposure: dict[int, list[np.ndarray]] = {}
    positions = np.zeros((n_render, 3))
    rots = np.zeros((n_render, 3, 3))
    chunks = []
    with progress(f"simulating {c.preset}", total=n_render, unit="frames",
                  enabled=show_progress) as bar:
        for i, t in enumerate(render_t):
            r_wc, center = traj.world_from_cam(t)
            positions[i], rots[i] = center, r_wc
            r_cw = r_wc.T
            t_cw = -r_cw @ center
            img, depth = room.render(r_cw, t_cw, k_r, w_r, h_r, rays)
            if ss > 1:
                img = cv2.resize(img, (c.width, c.height), interpolation=cv2.INTER_AREA)
            mask = None
            if faces:
                img, mask = draw_faces(img, faces, t, r_cw, t_cw, k, depth, photos)
            img = img * c.illumination
            chunks.append(sensor.step(img, t * 1e6))
            # exposures this frame contributes to
            for j in range(i - half_exp, i + half_exp + 1):
                if j in aps_slot:
                    exposure.setdefault(j, []).append(img)
            if i in aps_slot:
                sharp[aps_slot[i]] = np.minimum(img / max(c.illumination, 1e-6), 1.0)
                if masks is not None and mask is not None:
                    masks[aps_slot[i]] = mask
            done = i - half_exp
            if done in aps_slot:
                window = exposure.pop(done)
                exp_ms, g = exposure_ms, gain
                if metered:  # average metering of the frame at the exposure's centre
                    exp_ms, g = aps_exposure(c, float(window[half_exp].mean()) / albedo)
                    n = max(1, int(round(exp_ms * 1e-3 * c.fps_render)))
                    window = window[half_exp - (n - 1) // 2: half_exp + n // 2 + 1]
                    exposures[aps_slot[done]], gains[aps_slot[done]] = exp_ms, g
                mean = np.mean(window, 0)
                frames[aps_slot[done]] = (_aps_photon_frame(mean, c, exp_ms, g, rng)
                                          if c.aps_model == "photon" else _aps_frame(mean, c, rng))
            bar.advance(1)
    ev = np.concatenate(chunks)
    return SimResult(
        config=c, events=Recording(ev, c.width, c.height),
        frame_times_us=np.rint(render_t[aps_idx] * 1e6).astype(np.int64), frames=frames,
        sharp=sharp, masks=masks, exposure_ms=exposures, gain=gains,
        pose_times_us=np.rint(render_t * 1e6).astype(np.int64),
        positions=positions, quats=rotmat_to_quat(rots),
        markers=np.stack([m.position for m in room.markers]))


def _board(c: SimConfig) -> tuple[Quad, BoardSweep] | None:
    """The checkerboard on the north wall (2 cm before it, its centre 1.5 m up) and the camera
    waved before it, when ``c.board`` asks for one."""
    if not max(c.board):
        return None
    x, y, _ = c.room_size
    center = np.array([x / 2, y - 0.02, 1.5])
    right, down, normal = np.array([1.0, 0, 0]), np.array([0, 0, -1.0]), np.array([0, -1.0, 0])
    quad = checkerboard_quad(center, right, down, c.board, c.board_square_m)
    return quad, BoardSweep(center, right, down, normal, BoardSweepSpec(), c.seed)


def aps_exposure(c: SimConfig, light: float | None = None) -> tuple[float, float]:
    """(exposure ms, analog gain) of the intensity camera. ``additive``: the preset's. ``photon``:
    auto-exposure as a camera meters it: the exposure that collects at ``light`` (a fraction
    of full light; default the scene's uniform ``illumination``; a lamp-lit scene passes each
    frame's mean radiance over the room's mean albedo) what ``exposure_ms`` collects at full
    light, capped at ``aps_max_exposure`` of the frame period; the shortfall made up by analog
    gain (which amplifies the noise with the signal)."""
    if c.aps_model == "additive":
        return c.exposure_ms, c.aps_gain
    if c.aps_model != "photon":
        raise EvtoolError(f"aps_model must be additive or photon, got {c.aps_model!r}")
    want = c.exposure_ms / max(c.illumination if light is None else light, 1e-9)
    exposure = min(want, c.aps_max_exposure * 1000.0 / c.aps_fps)
    return exposure, max(1.0, want / exposure) * c.aps_gain


def _aps_photon_frame(radiance: np.ndarray, c: SimConfig, exposure_ms: float, gain: float,
                      rng: np.random.Generator) -> np.ndarray:
    """Intensity-camera frame from collected electrons: radiance 1 at illumination 1 and the
    reference exposure (``exposure_ms``) fills 80% of the well; Poisson shot noise (Gaussian
    approximation), read noise = full well / 10^(DR/20) (51 dB: 56 e- of 20,000), saturation at
    the full well, analog gain, 8-bit quantisation of the same scale as the additive model."""
    white = 0.8 * c.aps_full_well_e  # electrons for radiance 1 at the reference exposure
    e = radiance * (exposure_ms / c.exposure_ms) * white  # radiance already holds illumination
    read = c.aps_full_well_e / 10 ** (c.aps_dynamic_range_db / 20)
    e = e + rng.normal(0.0, 1.0, e.shape) * np.sqrt(np.maximum(e, 0) + read ** 2)
    e = np.minimum(e, c.aps_full_well_e)
    return np.clip(np.rint(e * gain / white * 255), 0, 255).astype(np.uint8)


def _aps_frame(radiance: np.ndarray, c: SimConfig, rng: np.random.Generator) -> np.ndarray:
    """Intensity-camera frame: gain, shot + read noise, 8-bit quantisation."""
    v = radiance * c.aps_gain
    if c.aps_noise > 0:  # read noise + shot noise (std ~ sqrt of the signal)
        sigma = c.aps_noise + 0.01 * np.sqrt(np.maximum(v, 0))
        v = v + rng.normal(0.0, 1.0, v.shape) * sigma
    return np.clip(np.rint(v * 255), 0, 255).astype(np.uint8)


def write_scene(result: SimResult, out_dir: str | Path, *, txt: bool = True, npz: bool = True,
                overwrite: bool = False) -> Path:
    """Write the ECD-layout scene directory; returns it. Built beside ``out_dir`` and swapped in
    whole when written: a directory of an earlier simulated scene (its output marker, not a
    ``scene.yaml``, which real recordings may have too) is replaced; another non-empty
    directory (a user's own recording, say) is refused unless ``overwrite``, which replaces it
    whole."""
    final = Path(out_dir)
    with replace_on_success(final, SCENE_KIND, command="evtool simulate", what="simulated scene",
                            overwrite=overwrite) as out:
        _write_scene_files(result, out, txt=txt, npz=npz)
    return final


def _write_scene_files(result: SimResult, out: Path, *, txt: bool, npz: bool) -> None:
    c = result.config
    if txt:
        write_events(out / "events.txt", result.events)
    if npz:
        write_events(out / "events.npz", result.events)
    _write_frames(out, "images", "frame", result.frame_times_us, result.frames)
    if result.masks is not None:
        _write_frames(out, "masks", "mask", result.frame_times_us, result.masks)
    gt = np.column_stack([result.pose_times_us / 1e6, result.positions, result.quats])
    np.savetxt(out / "groundtruth.txt", gt, fmt="%.6f " + " ".join(["%.9f"] * 7))
    k = c.intrinsics
    dist = " ".join(f"{v:.6f}" for v in c.distortion)
    (out / "calib.txt").write_text(f"{k[0, 0]:.6f} {k[1, 1]:.6f} {k[0, 2]:.6f} {k[1, 2]:.6f} {dist}\n")
    import yaml

    meta = {
        "format_version": FORMAT_VERSION,
        "generator": "evtool simulate",
        "width": c.width,
        "height": c.height,
        "num_events": len(result.events),
        "num_frames": int(len(result.frames)),
        "markers": result.markers.round(6).tolist(),
        "config": _plain(dataclasses.asdict(c)),
    }
    (out / SCENE_MARKER).write_text(yaml.safe_dump(meta, sort_keys=False))


def _write_frames(out: Path, folder: str, prefix: str, times_us: np.ndarray, images: np.ndarray
                  ) -> None:
    """PNG per frame in ``out/folder`` plus ``out/folder.txt`` (``t folder/prefix_XXXXXXXX.png``)."""
    (out / folder).mkdir(parents=True, exist_ok=True)
    lines = []
    for j, (t, img) in enumerate(zip(times_us, images, strict=True)):
        name = f"{folder}/{prefix}_{j:08d}.png"
        cv2.imwrite(str(out / name), img)
        lines.append(f"{t / 1e6:.6f} {name}")
    (out / f"{folder}.txt").write_text("\n".join(lines) + "\n")


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def simulate_scene(out_dir: str | Path, config: SimConfig, **write_kw: Any) -> Path:
    """``simulate`` then ``write_scene``."""
    return write_scene(simulate(config), out_dir, **write_kw)


