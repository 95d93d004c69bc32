"""Dataclass configs for `sgtool slam`; TOML recipes and ``--set key=value`` overrides.

A recipe is a TOML file whose tables mirror the dataclasses below::

    seed = 0
    [tracking]
    iterations = 40
    [mapping]
    every = 2

Resolution order: dataclass defaults < recipe < ``--set`` overrides (dotted keys such as
``tracking.iterations=60``). Unknown keys raise :class:`~sgtool.errors.ConfigError` naming the
key and the closest valid names; values are coerced to the field's type (``int``, ``float``,
``bool``, ``str``, ``list[str]``; a ``Literal`` field takes a string, checked by
:func:`validate`). Keys that existed once and were removed (:data:`REMOVED_KEYS`) raise a
ConfigError saying so in a recipe or ``--set``; in a stored config (a checkpoint's, read by
:meth:`SlamConfig.from_dict`) they are dropped, so old run folders still resume.

Each part of the SLAM gets its own section (``TrackingConfig`` to the tracker,
``MappingConfig`` to the mapper, ``BAConfig`` + ``MappingConfig`` to bundle adjustment,
:meth:`DensifyConfig.strategy` / :meth:`PruneConfig.strategy` build the map strategies), and
``RenderConfig`` becomes one :class:`~sgtool.render.renderer.Renderer`.

Example:
    >>> cfg = load_config("synthetic", ["tracking.iterations=10"])
    >>> cfg.tracking.iterations
    10
"""

from __future__ import annotations

import dataclasses
import difflib
import logging
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import tomllib

from sgtool.errors import ConfigError

if TYPE_CHECKING:
    from sgtool.map.densify import DensifyStrategy
    from sgtool.map.prune import PruneStrategy

log = logging.getLogger(__name__)

RECIPE_DIR = Path(__file__).resolve().parent / "recipes"


# string choices (``typing.get_args`` lists them; :func:`validate` checks them) ------------
BackendName = Literal["auto", "reference", "native", "gsplat", "dense"]
OdometryMode = Literal["off", "previous", "model", "both"]
TrackingStart = Literal["lowest_loss", "odometry"]
OdometryMethod = Literal["hybrid", "point_to_plane", "intensity"]
SemanticsSource = Literal["gt", "none", "net"]
BASelection = Literal["covisible", "recent"]
BATerm = Literal["sem", "rgb", "depth", "geo"]
BAOptimise = Literal["poses", "map", "both"]

#: dotted keys that were removed -> why; a recipe or ``--set`` naming one is an error
REMOVED_KEYS = {
    "tracking.first_iterations": "frame 0 is never tracked (its pose is the identity / GT anchor)",
    "prune.min_age": "opacity pruning never looked at a Gaussian's age",
}


@dataclass
class DataConfig:
    """Which frames are read and at what resolution the SLAM runs."""

    downscale: float = 0.5  # SLAM image size = source size x downscale
    crop: int = 0  # pixels removed from every border after downscaling
    start: int = 0  # first source frame
    stride: int = 1  # use every stride-th source frame
    max_frames: int = 0  # 0 = all frames
    depth_max_m: float = 0.0  # depths beyond this are treated as invalid (0 = no limit)
    register_depth: bool = True  # recordings with depth in its own camera's frame (.mkv):
    # reproject it into the colour camera (true) or keep the depth camera's frame (false)
    rgb_topic: str = ""  # ROS bags: the colour image topic ("" = the only one)
    depth_topic: str = ""  # ROS bags: the depth image topic ("" = the only one)
    max_time_diff_ms: float = 20.0  # recordings / TUM: largest colour-depth gap of a frame
    prefetch: bool = True  # read frame i+1 (and run its odometry) on a background thread
    # while frame i is processed; the same results byte for byte (docs/slam.md, "Read-ahead")


@dataclass
class RenderConfig:
    backend: BackendName = "auto"  # auto | native | reference | gsplat | dense
    near: float = 0.01  # metres


@dataclass
class TrackingConfig:
    """Per-frame camera pose optimisation (Gaussians frozen)."""

    iterations: int = 40  # Adam steps per frame
    lr_quat: float = 0.002  # learning rate of the unnormalised w2c quaternion
    lr_trans: float = 0.002  # learning rate of the w2c translation, metres
    lr_decay: float = 0.1  # learning rates decay exponentially to this fraction at the end
    rgb_weight: float = 0.5
    depth_weight: float = 1.0
    sil_threshold: float = 0.99  # pixels used: silhouette above this and valid depth
    min_pixels: int = 100  # fewer usable pixels -> fall back to silhouette > 0.5
    normalize_depth: bool = True  # compare depth / silhouette (removes the 1 - Sil shrink)
    constant_velocity: bool = True  # initialise with the previous relative motion
    no_velocity_passes: int = 1  # frame 1 (no motion estimate yet): tracking passes, each
    # restarting at the previous pass's pose with a freshly selected pixel set
    max_jump_m: float = 0.3  # pose farther than this from the initial guess = failure
    max_jump_deg: float = 20.0  # rotation farther than this from the guess = failure
    explode_factor: float = 20.0  # loss above this x the running median = failure
    use_gt_first_pose: bool = True  # anchor frame 0 at its ground-truth pose when known
    odometry: OdometryMode = "off"  # more initial guesses from Open3D RGB-D odometry at the
    # SLAM resolution: "off", "previous" (against the last well-tracked frame), "model"
    # (against the map rendered at the constant-velocity guess) or "both"
    odometry_method: list[str] = field(default_factory=lambda: ["point_to_plane"])  # one
    # guess per method (hybrid | point_to_plane | intensity); the rendered loss picks
    odometry_downscale: float = 0.0  # odometry images: the source scaled by this (same
    # crop and depth cut); 0 = the SLAM resolution
    odometry_reference_every: int = 1  # "previous": the reference frame is kept until a good
    # frame at least this many frames later replaces it (1 = the last good frame); errors then
    # add up once per reference, not once per frame. A rejected odometry against an older
    # reference is retried against the last good frame.
    start: TrackingStart = "lowest_loss"  # lowest_loss: start from the guess with the lowest
    # rendered loss; odometry: from the odometry guesses in order, constant velocity only as
    # the retry
    odometry_min_fitness: float = 0.3  # odometry with fewer matched pixels is not a guess
    backtrack: float = 0.0  # a step that raises the loss is undone and the learning rates
    # multiplied by this (0 = off: plain Adam with the exponential decay)
    converge_patience: int = 0  # stop when the best loss improved < converge_rel (relative)
    converge_rel: float = 1e-3  # over this many iterations (0 = always run all iterations)
    inlier_depth_m: float = 0.05  # a tracked pixel is an inlier when |depth error| < this
    min_inlier_share: float = 0.0  # fewer inliers among the tracked pixels = failure (0 = off)
    fail_factor: float = 0.0  # final loss above this x the running median = failure and a
    # retry from the other guess (0 = off; explode_factor is the last-resort bound)
    odometry_noise_m: float = 0.0  # tests / benchmarks only: reproducible drift, a seeded
    odometry_noise_deg: float = 0.0  # bias + jitter on every tracking guess (0 = off; see
    # sgtool/slam/odometry_noise.py)


@dataclass
class MappingConfig:
    """Map optimisation on a window of keyframes plus the current frame."""

    every: int = 1  # map on every k-th frame (the paper uses 8)
    iterations: int = 30  # Adam steps per mapping call
    keyframe_iterations: int = -1  # steps on a frame that becomes a keyframe (-1 = iterations)
    first_iterations: int = 100  # steps on the first frame
    lr_means: float = 0.00002
    first_lr_means: float = 0.002  # on the first frame: lets the map absorb the compositing bias
    lr_log_radii: float = 0.001
    lr_rgb: float = 0.0025
    lr_opacity: float = 0.05
    lr_embeddings: float = 0.0025
    lr_classifier: float = 0.001
    feature_weight: float = 0.01
    ce_weight: float = 0.01
    rgb_weight: float = 0.5
    ssim_lambda: float = 0.2  # rgb term = (1 - l) L1 + l (1 - SSIM)
    depth_weight: float = 1.0
    current_frame_share: float = 0.5  # probability that an iteration uses the current frame

    def iterations_for(self, keyframe: bool) -> int:
        """Adam steps of a (non-first) mapping call on a frame that becomes a keyframe or not."""
        if keyframe and self.keyframe_iterations >= 0:
            return self.keyframe_iterations
        return self.iterations

    def param_lrs(self) -> dict[str, float]:
        """Learning rate per GaussianMap parameter (the one table mapping and BA use)."""
        return {
            "means": self.lr_means,
            "log_radii": self.lr_log_radii,
            "rgb": self.lr_rgb,
            "opacity_logits": self.lr_opacity,
            "embeddings": self.lr_embeddings,
        }


@dataclass
class KeyframeConfig:
    every: int = 5  # every k-th frame becomes a keyframe (the first always does)
    window: int = 4  # keyframes (besides the current frame) used per mapping call
    overlap_samples: int = 1600  # pixels of the current frame projected into keyframes
    min_overlap: float = 0.05  # keyframes seeing less than this fraction are never chosen


@dataclass
class DensifyConfig:
    enabled: bool = True
    sil_threshold: float = 0.5  # add where silhouette is below this
    depth_error_factor: float = 50.0  # ... or rendered depth behind by > factor x median error
    subsample: int = 1  # use every k-th candidate pixel along rows and columns
    init_opacity: float = 0.99  # opacity of new Gaussians (also the first frame's)
    radius_factor: float = 0.8  # radius = factor x depth / focal length

    def strategy(self) -> DensifyStrategy:
        """The :class:`~sgtool.map.densify.DensifyStrategy` with these settings."""
        from sgtool.map.densify import DensifyStrategy

        return DensifyStrategy(
            self.sil_threshold, self.depth_error_factor, self.subsample, self.init_opacity,
            self.radius_factor,
        )  # fmt: skip


@dataclass
class PruneConfig:
    enabled: bool = True
    min_opacity: float = 0.005
    max_radius_fraction: float = 0.1  # of the scene radius

    def strategy(self) -> PruneStrategy:
        """The :class:`~sgtool.map.prune.PruneStrategy` with these settings."""
        from sgtool.map.prune import PruneStrategy

        return PruneStrategy(self.min_opacity, self.max_radius_fraction)


@dataclass
class SemanticsConfig:
    source: SemanticsSource = "gt"  # gt (dataset labels) | none | net (a 2D model, see seg_model)
    num_features: int = 16  # embedding channels per Gaussian
    seg_model: str = ""  # net: model file from `sgtool train-seg` (or the authors' checkpoint)
    backbone_weights: str = ""  # net with a dinov2-head model: local DINOv2 weights
    net_min_confidence: float = 0.0  # net: no semantic loss where the model's top p is below
    net_border_px: int = 0  # net: no semantic loss within this many pixels of the frame edge
    classifier_init_scale: float = 10.0  # classifier weight = scale x prototypes at start


@dataclass
class EvalConfig:
    every: int = 5  # evaluate renders on every k-th frame
    holdout_every: int = 0  # every k-th frame (k > 0) is kept out of keyframes and mapping


@dataclass
class BAConfig:
    """Semantic-informed bundle adjustment (sgtool/slam/bundle_adjustment.py)."""

    enabled: bool = False
    every: int = 16  # run after mapping on every k-th frame
    window: int = 8  # keyframes per call
    selection: BASelection = "covisible"  # covisible: newest + those seeing it most
    # | recent: last k
    iterations: int = 15  # Adam steps per call
    terms: list[BATerm] = field(default_factory=lambda: ["sem", "rgb", "depth", "geo"])  # sem,
    # rgb, depth: the paper's render warp terms; geo: observed depth point-to-plane between views
    optimise: BAOptimise = "both"  # what BA moves: poses | map | both (the paper: both)
    sem_weight: float = 0.004  # L_BA = sem_weight L_sem + rgb_weight L_rgb + depth_weight L_depth
    rgb_weight: float = 0.5
    depth_weight: float = 1.0
    obs_weight: float = 1.0  # x each keyframe's own observation loss (0 = warp terms only)
    min_overlap: float = 0.2  # keyframe pairs co-visible below this fraction are not used
    max_pairs: int = 8  # at most this many directed pairs (the most co-visible ones)
    sil_threshold: float = 0.9  # warp pixels need silhouette above this in both views
    occlusion_threshold_m: float = 0.05  # |projected depth - partner depth| above = occluded
    lr_quat: float = 0.004  # learning rate of each pose's rotation correction
    lr_trans: float = 0.004  # learning rate of each pose's translation correction, metres
    map_lr_scale: float = 1.0  # x mapping.lr_* for the Gaussians (0 = poses only)
    overlap_samples: int = 400  # pixels per keyframe projected to measure co-visibility
    max_jump_m: float = 0.1  # a keyframe moved further than this = diverged, stop
    recent_frames: int = 4  # also refine up to this many non-keyframe frames tracked since
    # the previous call, evenly spaced (0 = keyframes only)
    final: bool = True  # one more call after the last frame (covers the sequence's tail)
    min_gain: float = 0.1  # keep the render stage's result only if it lowers its objective by
    # this fraction of its start value (0 = any decrease)
    # the geometric term (observed depth maps, point-to-plane, Huber; "geo" in terms)
    geo_weight: float = 1.0  # x the mean Huber point-to-plane loss in the render stage's objective
    geo_iterations: int = 6  # Gauss-Newton steps of the geometric stage (poses; 0 = none)
    geo_max_pairs: int = 48  # directed pairs of the geometric stage and the guard (0 = all)
    geo_partners: int = 0  # > 0: only each view's k most co-visible partners pair up (0 = any)
    geo_samples: int = 1200  # pixels per view on a regular grid (as many again held out)
    geo_huber_m: float = 0.01  # Huber threshold of the point-to-plane residual, metres
    geo_edge_rel: float = 0.05  # depth's second difference above this share of it = an edge
    geo_normal_deg: float = 3.0  # a pixel's 3x3 normals further from their mean: no normal
    # (a crease; noisy depth, e.g. Kinect, needs ~20)
    geo_max_normal_deg: float = 30.0  # source and target normals further apart = no match
    # the guard: held-out pixels (not in any objective), every co-visible pair of the window
    guard: bool = True  # accept a pose change only if the held-out consistency improves
    guard_inlier_m: float = 0.01  # held-out |point-to-plane residual| below = inlier
    guard_min_gain: float = 0.01  # needed relative drop of the held-out truncated residual
    guard_photo: bool = True  # and the observed colours of the held-out matches (colour is in
    # no objective of the geometric stage; no render) must agree as well as before
    guard_photo_rel: float = 0.01  # allowed relative rise of that colour L1
    guard_map: bool = False  # and the map rendered at the new poses must explain the moved
    # views as well as at the old ones (depth inlier share, colour L1)
    guard_rgb_rel: float = 0.01  # allowed relative rise of that colour L1
    guard_map_views: int = 4  # the map check renders the views that moved most (0 = all)
    after_loop: bool = True  # with loop closure: one call over the keyframes a loop
    # correction moved, after the pose graph (ba.window of them, the most moved)
    move_map: bool = True  # an accepted poses-only result moves the Gaussians with the
    # correction of the frame they were born at (as a loop correction does), so the frames
    # tracked after the call see a map that agrees with the corrected keyframes


@dataclass
class LoopConfig:
    """Loop closure and relocalisation (sgtool/slam/loop/, docs/slam.md "Loop closure")."""

    enabled: bool = False  # keyframe database, loop candidates, pose graph, map correction
    exclude_recent: int = 10  # the newest keyframes are never loop candidates of a keyframe
    top_k: int = 3  # candidates per source (appearance, pose) and keyframe
    min_score: float = 0.05  # appearance retrieval: lowest bag-of-words similarity kept
    pose_max_distance_m: float = 0.5  # pose candidates: camera centres closer than this
    pose_max_angle_deg: float = 30.0  # ... viewing directions closer than this
    min_covisibility: float = 0.3  # ... sharing at least this share of projected points
    max_points: int = 3000  # points (with normals and colours) kept per keyframe
    num_features: int = 500  # ORB keypoints per keyframe
    min_inliers: int = 20  # verification: 3D-3D RANSAC inliers of the feature matches
    min_fitness: float = 0.3  # ... Open3D ICP fitness (share of points matched)
    max_rmse_m: float = 0.02  # ... ICP inlier RMSE
    max_accepted: int = 2  # verification of a keyframe's candidates (best first) stops after
    # this many accepted loops (0 = verify every candidate)
    max_correspondence_distance: float = 0.05  # pose graph: line-process scale, metres
    edge_prune_threshold: float = 0.25  # loops whose line-process weight ends below are pruned
    preference_loop_closure: float = 1.0  # weight of loop edges against odometry edges
    min_correction_m: float = 0.005  # a solve moving no keyframe by this much corrects
    # nothing (its loops stay in the graph)
    correction_keyframes: int = 2  # moved keyframes refined by mapping after a correction
    correction_iterations: int = 5  # mapping iterations per refined keyframe
    merge_distance_factor: float = 1.0  # duplicates: centres closer than this x their radii
    # (born >= exclude_recent keyframes apart, one moved by the correction); 0 = keep all
    relocalise: bool = True  # after relocalise_after failed tracks in a row: find the pose
    # by appearance against the keyframe database and resume from it
    relocalise_after: int = 1  # K: failed tracks in a row before relocalisation is tried
    max_database_mb: float = 0.0  # refuse a run whose database would exceed this (0 = the
    # memory available when the run starts)


@dataclass
class CheckpointConfig:
    every: int = 10  # write RUN/checkpoint.pt every k frames (and at the end); 0 = end only


@dataclass
class SlamConfig:
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda
    data: DataConfig = field(default_factory=DataConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    prune: PruneConfig = field(default_factory=PruneConfig)
    semantics: SemanticsConfig = field(default_factory=SemanticsConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    ba: BAConfig = field(default_factory=BAConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_toml(self) -> str:
        return dump_toml(self.to_dict())

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "config") -> SlamConfig:
        """A stored config (``to_dict`` of an earlier run): keys of :data:`REMOVED_KEYS` are
        dropped (they had no effect), unknown keys are errors."""
        cfg = cls()
        _apply_table(cfg, d, prefix="", source=source, drop_removed=True)
        validate(cfg)
        return cfg


# loading ------------------------------------------------------------------------------------
def recipe_names() -> list[str]:
    return sorted(p.stem for p in RECIPE_DIR.glob("*.toml"))


def recipe_path(recipe: str | Path) -> Path:
    """A recipe name (``synthetic``) or a path to a ``.toml`` file -> existing path."""
    p = Path(recipe)
    if p.suffix == ".toml" or p.exists() or "/" in str(recipe):
        if not p.is_file():
            raise ConfigError(f"recipe file {p} does not exist; pass a .toml path or a recipe name")
        return p
    cand = RECIPE_DIR / f"{recipe}.toml"
    if not cand.is_file():
        names = recipe_names()
        close = difflib.get_close_matches(str(recipe), names, n=3)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise ConfigError(
            f"unknown recipe {recipe!r}{hint}; "
            f"choose one of {', '.join(names)} or pass a .toml path"
        )
    return cand


def load_config(
    recipe: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()
) -> SlamConfig:
    """Defaults, then the recipe (name or path), then ``key=value`` overrides."""
    cfg = SlamConfig()
    if recipe is not None:
        path = recipe_path(recipe)
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"recipe {path} is not valid TOML ({exc}); fix the file") from exc
        _apply_table(cfg, data, prefix="", source=f"recipe {path}")
    for ov in overrides:
        apply_override(cfg, ov)
    validate(cfg)
    return cfg


def apply_override(cfg: SlamConfig, text: str) -> None:
    """Apply one ``section.key=value`` override in place."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} is not key=value; write e.g. tracking.iterations=60")
    key, raw = (s.strip() for s in text.split("=", 1))
    parts = key.split(".")
    _check_removed(key, "--set")
    obj: Any = cfg
    for i, part in enumerate(parts):
        names = [f.name for f in dataclasses.fields(obj)]
        if part not in names:
            _unknown(
                ".".join(parts[: i + 1]), part, obj, prefix=".".join(parts[:i]), source="--set"
            )
        if i < len(parts) - 1:
            obj = getattr(obj, part)
            if not dataclasses.is_dataclass(obj):
                raise ConfigError(f"--set {key}: {'.'.join(parts[: i + 1])} is not a section")
    hint = _hints(type(obj))[parts[-1]]
    if dataclasses.is_dataclass(getattr(obj, parts[-1])):
        raise ConfigError(f"--set {key}: is a section; set one of its keys, e.g. {key}.<name>=...")
    setattr(obj, parts[-1], _coerce(_parse_scalar(raw), hint, key, "--set"))


def _parse_scalar(raw: str) -> Any:
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        if "," in raw:
            return [s.strip() for s in raw.split(",") if s.strip()]
        return raw


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _unknown(full: str, part: str, obj: Any, prefix: str, source: str) -> None:
    names = [f.name for f in dataclasses.fields(obj)]
    dotted = [f"{prefix}.{n}" if prefix else n for n in names]
    close = difflib.get_close_matches(part, names, n=3, cutoff=0.5)
    close_full = [f"{prefix}.{c}" if prefix else c for c in close]
    hint = f"did you mean {', '.join(close_full)}?" if close else f"valid keys: {', '.join(dotted)}"
    raise ConfigError(f"{source}: unknown key {full!r}; {hint}")


def _check_removed(full: str, source: str) -> None:
    if full in REMOVED_KEYS:
        raise ConfigError(f"{source}: key {full!r} was removed ({REMOVED_KEYS[full]}); delete it")


def _apply_table(
    obj: Any, table: dict[str, Any], prefix: str, source: str, drop_removed: bool = False
) -> None:
    hints = _hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    for key, value in table.items():
        full = f"{prefix}.{key}" if prefix else key
        if full in REMOVED_KEYS and drop_removed:
            log.debug("%s: dropped removed key %s", source, full)
            continue
        _check_removed(full, source)
        if key not in names:
            _unknown(full, key, obj, prefix, source)
        cur = getattr(obj, key)
        if dataclasses.is_dataclass(cur):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: {full} must be a table [{full}], not a value")
            _apply_table(cur, value, full, source, drop_removed)
        else:
            setattr(obj, key, _coerce(value, hints[key], full, source))


def _coerce(value: Any, hint: Any, key: str, source: str) -> Any:
    origin = typing.get_origin(hint)
    try:
        if hint is bool:
            if isinstance(value, bool):
                return value
            if isinstance(value, str) and value.lower() in ("true", "yes", "on", "1"):
                return True
            if isinstance(value, str) and value.lower() in ("false", "no", "off", "0"):
                return False
            if isinstance(value, int) and value in (0, 1):
                return bool(value)
            raise ValueError
        if hint is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError
            return int(value)
        if hint is float:
            if isinstance(value, bool):
                raise ValueError
            return float(value)
        if hint is str or origin is Literal:  # a Literal's choices are checked by validate
            if isinstance(value, dict | list):
                raise ValueError
            return str(value)
        if origin is list:
            (inner,) = typing.get_args(hint)
            if isinstance(value, str):
                value = [s.strip() for s in value.split(",") if s.strip()]
            if not isinstance(value, list):
                raise ValueError
            return [_coerce(v, inner, key, source) for v in value]
    except (ValueError, TypeError):
        pass
    else:
        return value
    tname = getattr(hint, "__name__", str(hint))
    raise ConfigError(f"{source}: {key} = {value!r} is not a valid {tname}; fix the value")


def _choices(hint: Any) -> str:
    names = typing.get_args(hint)
    return ", ".join(names[:-1]) + f" or {names[-1]}" if len(names) > 1 else names[0]


def _odometry_methods_ok(names: list[str]) -> bool:
    return bool(names) and all(m in typing.get_args(OdometryMethod) for m in names)


def validate(cfg: SlamConfig) -> None:
    """Choices of the ``Literal`` fields and range checks that a type check cannot do."""
    backends = typing.get_args(BackendName)
    terms = typing.get_args(BATerm)
    bad_terms = [t for t in cfg.ba.terms if t not in terms]
    checks = [
        (cfg.data.downscale > 0, "data.downscale must be > 0"),
        (cfg.data.crop >= 0, "data.crop must be >= 0"),
        (cfg.data.stride >= 1, "data.stride must be >= 1"),
        (cfg.data.max_frames >= 0, "data.max_frames must be >= 0 (0 = all)"),
        (cfg.data.max_time_diff_ms > 0, "data.max_time_diff_ms must be > 0"),
        (cfg.render.backend in backends, f"render.backend must be one of {', '.join(backends)}"),
        (cfg.tracking.iterations >= 0, "tracking.iterations must be >= 0"),
        (cfg.tracking.no_velocity_passes >= 1, "tracking.no_velocity_passes must be >= 1"),
        (
            cfg.tracking.odometry in typing.get_args(OdometryMode),
            f"tracking.odometry must be {_choices(OdometryMode)}",
        ),
        (
            _odometry_methods_ok(cfg.tracking.odometry_method),
            f"tracking.odometry_method must list {_choices(OdometryMethod)} (e.g. "
            "point_to_plane,hybrid)",
        ),
        (cfg.tracking.odometry_downscale >= 0, "tracking.odometry_downscale must be >= 0"),
        (
            cfg.tracking.odometry_reference_every >= 1,
            "tracking.odometry_reference_every must be >= 1 (1 = the last good frame)",
        ),
        (
            cfg.tracking.start in typing.get_args(TrackingStart),
            f"tracking.start must be {_choices(TrackingStart)}",
        ),
        (0.0 <= cfg.tracking.backtrack < 1.0, "tracking.backtrack must be in [0, 1)"),
        (cfg.tracking.converge_patience >= 0, "tracking.converge_patience must be >= 0"),
        (cfg.tracking.odometry_noise_m >= 0, "tracking.odometry_noise_m must be >= 0 (0 = off)"),
        (
            cfg.tracking.odometry_noise_deg >= 0,
            "tracking.odometry_noise_deg must be >= 0 (0 = off)",
        ),
        (
            0.0 <= cfg.tracking.min_inlier_share <= 1.0,
            "tracking.min_inlier_share must be in [0, 1]",
        ),
        (cfg.mapping.every >= 1, "mapping.every must be >= 1"),
        (cfg.mapping.iterations >= 0, "mapping.iterations must be >= 0"),
        (
            cfg.mapping.keyframe_iterations >= -1,
            "mapping.keyframe_iterations must be >= 0 (or -1 = mapping.iterations)",
        ),
        (cfg.keyframes.every >= 1, "keyframes.every must be >= 1"),
        (cfg.keyframes.window >= 0, "keyframes.window must be >= 0"),
        (
            cfg.semantics.source in typing.get_args(SemanticsSource),
            f"semantics.source must be {_choices(SemanticsSource)}",
        ),
        (
            cfg.semantics.source != "net" or bool(cfg.semantics.seg_model),
            "semantics.source=net needs semantics.seg_model (--seg-model FILE)",
        ),
        (cfg.semantics.num_features >= 1, "semantics.num_features must be >= 1"),
        (cfg.eval.every >= 1, "eval.every must be >= 1"),
        (cfg.eval.holdout_every >= 0, "eval.holdout_every must be >= 0 (0 = off)"),
        (cfg.eval.holdout_every != 1, "eval.holdout_every=1 would hold out every frame"),
        (cfg.checkpoint.every >= 0, "checkpoint.every must be >= 0"),
        (cfg.ba.every >= 1, "ba.every must be >= 1"),
        (cfg.ba.recent_frames >= 0, "ba.recent_frames must be >= 0 (0 = keyframes only)"),
        (0 <= cfg.ba.min_gain < 1, "ba.min_gain must be in [0, 1)"),
        (
            cfg.ba.optimise in typing.get_args(BAOptimise),
            f"ba.optimise = {cfg.ba.optimise!r}; use {_choices(BAOptimise)}",
        ),
        (cfg.ba.geo_iterations >= 0, "ba.geo_iterations must be >= 0"),
        (cfg.ba.geo_max_pairs >= 0, "ba.geo_max_pairs must be >= 0 (0 = all)"),
        (cfg.ba.geo_partners >= 0, "ba.geo_partners must be >= 0 (0 = any pair)"),
        (cfg.ba.geo_samples >= 1, "ba.geo_samples must be >= 1"),
        (cfg.ba.geo_huber_m > 0, "ba.geo_huber_m must be > 0 (metres)"),
        (0 < cfg.ba.geo_normal_deg < 90, "ba.geo_normal_deg must be in (0, 90) degrees"),
        (cfg.ba.guard_inlier_m > 0, "ba.guard_inlier_m must be > 0 (metres)"),
        (0 <= cfg.ba.guard_min_gain < 1, "ba.guard_min_gain must be in [0, 1)"),
        (cfg.ba.guard_photo_rel >= 0, "ba.guard_photo_rel must be >= 0"),
        (cfg.ba.guard_map_views >= 0, "ba.guard_map_views must be >= 0 (0 = all)"),
        (
            not bad_terms,
            f"ba.terms has unknown entries {bad_terms}; use any of {', '.join(terms)}",
        ),
        (
            cfg.ba.selection in typing.get_args(BASelection),
            f"ba.selection = {cfg.ba.selection!r}; use {_choices(BASelection)}",
        ),
        (cfg.loop.exclude_recent >= 1, "loop.exclude_recent must be >= 1"),
        (cfg.loop.top_k >= 1, "loop.top_k must be >= 1"),
        (cfg.loop.max_accepted >= 0, "loop.max_accepted must be >= 0 (0 = no limit)"),
        (cfg.loop.max_points >= 100, "loop.max_points must be >= 100"),
        (cfg.loop.num_features >= 50, "loop.num_features must be >= 50"),
        (cfg.loop.relocalise_after >= 1, "loop.relocalise_after must be >= 1"),
        (0 < cfg.loop.edge_prune_threshold < 1, "loop.edge_prune_threshold must be in (0, 1)"),
        (cfg.loop.max_correspondence_distance > 0, "loop.max_correspondence_distance must be > 0"),
        (cfg.loop.correction_iterations >= 0, "loop.correction_iterations must be >= 0"),
        (cfg.loop.merge_distance_factor >= 0, "loop.merge_distance_factor must be >= 0"),
        (cfg.loop.max_database_mb >= 0, "loop.max_database_mb must be >= 0 (0 = available)"),
        (cfg.device in ("auto", "cpu") or cfg.device.startswith("cuda"), "device: auto|cpu|cuda"),
    ]
    for ok, msg in checks:
        if not ok:
            raise ConfigError(f"invalid config: {msg}")


# TOML output --------------------------------------------------------------------------------
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if v is None:
        return '""'
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(d: dict[str, Any]) -> str:
    """Write a dict of scalars and (one level of) tables as TOML; ``tomllib`` reads it back."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for k, v in d.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"]
            lines += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"
