"""Type stubs of the native module ``pmrs._core`` (crate ``pm-py``).

These are the raw bindings; the documented public API is in ``pmrs``, ``pmrs.camera``,
``pmrs.sampling``, ``pmrs.se3``, ``pmrs.metrics`` and ``pmrs.rvs``.
"""

from typing import Any, Literal, Sequence

import torch

__version__: str
NERFW_LAST_DELTA: float
FUSED_MAX_AUTO_CHANNELS: int

Tensor = torch.Tensor
Tensors5 = tuple[Tensor, Tensor, Tensor, Tensor, Tensor]

# --- compositing (pm_render::composite, pm_render::fused) -----------------------------------
def composite(
    sigma: Tensor,
    deltas: Tensor,
    values: Tensor,
    *,
    t: Tensor | None = None,
    background: Tensor | None = None,
    backend: str = "torch",
) -> Tensors5:
    """(values [R,C], weights [R,N], transmittance [R,N], opacity [R], depth [R])."""

def composite_fused_backward(
    sigma: Tensor,
    deltas: Tensor,
    values: Tensor,
    weights: Tensor,
    transmittance: Tensor,
    *,
    t: Tensor | None = None,
    background: Tensor | None = None,
    grad_values: Tensor | None = None,
    grad_weights: Tensor | None = None,
    grad_transmittance: Tensor | None = None,
    grad_opacity: Tensor | None = None,
    grad_depth: Tensor | None = None,
    need_values: bool = True,
) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None, Tensor | None]:
    """Gradients w.r.t. (sigma, deltas, values, t, background)."""

def positional_encoding(x: Tensor, n_freqs: int, include_input: bool = True) -> Tensor: ...

# --- cameras and rays (pm_render::camera) ---------------------------------------------------
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    def __init__(self, fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> None: ...
    @staticmethod
    def from_fov_x(width: int, height: int, fov_x_rad: float) -> "Intrinsics": ...
    def scaled(self, factor: float) -> "Intrinsics": ...
    def matrix(self) -> list[list[float]]: ...

def rays_image(c2w: Tensor, intrinsics: Intrinsics) -> tuple[Tensor, Tensor, Tensor]: ...
def rays_posemap(c2w: Tensor, intrinsics: Intrinsics, stride: int = 16) -> tuple[Tensor, Tensor, Tensor]: ...
def rays_random(
    c2w: Tensor, intrinsics: Intrinsics, n: int, seed: int
) -> tuple[Tensor, Tensor, Tensor, Tensor]: ...
def opengl_to_opencv(c2w: Tensor) -> Tensor: ...

# --- sampling (pm_render::sampling) ---------------------------------------------------------
def sample_stratified(
    near: Tensor, far: Tensor, n: int, *, lindisp: bool = False, seed: int | None = None
) -> Tensor: ...
def sample_deltas(t: Tensor, last: float = ...) -> Tensor: ...
def sample_points(origins: Tensor, directions: Tensor, t: Tensor) -> Tensor: ...
def sample_pdf(bins: Tensor, weights: Tensor, n: int, *, seed: int | None = None) -> Tensor: ...
def sample_importance(
    t_coarse: Tensor, weights: Tensor, n_fine: int, *, seed: int | None = None
) -> Tensor: ...
def near_far_aabb(
    origins: Tensor, directions: Tensor, lo: Sequence[float], hi: Sequence[float], *, min_near: float = 0.0
) -> tuple[Tensor, Tensor]: ...

# --- SE(3) (pm_render::se3) -----------------------------------------------------------------
def se3_quat_to_matrix(quat: Tensor) -> Tensor: ...
def se3_matrix_to_quat(rot: Tensor) -> Tensor: ...
def se3_axis_angle_to_matrix(axis_angle: Tensor) -> Tensor: ...
def se3_matrix_to_axis_angle(rot: Tensor) -> Tensor: ...
def se3_inverse(pose: Tensor) -> Tensor: ...
def se3_compose(a: Tensor, b: Tensor) -> Tensor: ...
def se3_project_to_so3(m: Tensor) -> Tensor: ...
def se3_pose12_to_matrix(pose12: Tensor) -> Tensor: ...
def se3_exp(twist: Tensor) -> Tensor: ...
def se3_log(pose: Tensor) -> Tensor: ...
def se3_interpolate(a: Tensor, b: Tensor, s: Tensor) -> Tensor: ...

# --- metrics and RVS (pm_render::metrics, pm_render::rvs) -----------------------------------
def metrics_pose_errors(pred: Tensor, gt: Tensor) -> tuple[Tensor, Tensor]: ...
def metrics_summarize(
    t_err_m: Tensor, r_err_deg: Tensor, thresholds: Sequence[tuple[float, float]] | None = None
) -> dict[str, Any]: ...
def metrics_kmeans(points: Tensor, k: int, seed: int,
                   max_iter: int) -> tuple[Tensor, Tensor, int, bool]: ...
def metrics_outlier_analysis(
    train_c2w: Tensor, test_c2w: Tensor, t_err_m: Tensor, r_err_deg: Tensor,
    k: int, top_k: int, seed: int, max_iter: int,
) -> dict[str, Any]: ...
def rvs_perturb_poses(
    c2w: Tensor,
    trans_m: float | Sequence[float],
    rot_deg: float | Sequence[float],
    seed: int,
    clamp_positions: Tensor | None = None,
    margin_m: float | None = None,
) -> Tensor: ...

# --- refinement (pm_apr::refine) ---------------------------------------------------------------
def refine_poses(model: NerfModel, images: Tensor, intrinsics: Intrinsics, c2w: Tensor,
                 settings: Any, *, histograms: Tensor | None = None, apr: AprNet | None = None,
                 method: str, iterations: int, levels: int, coarse_fraction: float, lr: float,
                 lr_final: float, pixels: int, blur_sigma: float, robust: str,
                 robust_scale: float, seed: int, resample: bool, tol_t: float,
                 tol_r_deg: float, patience: int, chunk: int,
                 feature_weight: float, supersample: bool) -> dict[str, Any]: ...
def refine_defaults() -> dict[str, Any]: ...

# --- retrieval (pm_render::retrieval) ---------------------------------------------------------
def retrieval_thumbnail_descriptors(images: Tensor, size: int = 32) -> Tensor: ...
def retrieval_nearest(query: Tensor, database: Tensor, k: int = 1) -> tuple[Tensor, Tensor]: ...

class RetrievalIndex:
    def __init__(self, train_images: Tensor, train_c2w: Tensor, size: int = 32) -> None: ...
    def __len__(self) -> int: ...
    @property
    def size(self) -> int: ...
    def descriptors(self) -> Tensor: ...
    def localize(self, query_images: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(c2w [Q,4,4] float64, indices [Q] int64, scores [Q] float64), CPU tensors."""

# --- datasets (pm_render::data) --------------------------------------------------------------
class PosedImages:
    names: list[str]
    paths: list[str]
    world: dict[str, Any] | None
    def __len__(self) -> int: ...
    def __getitem__(self, i: int) -> dict[str, Any]: ...
    def poses(self, world: bool = True) -> Tensor: ...
    def images(self, indices: Sequence[int]) -> Tensor: ...
    def intrinsics(self, i: int) -> Intrinsics: ...

class UnlabelledImages:
    names: list[str]
    def __len__(self) -> int: ...
    def __getitem__(self, i: int) -> dict[str, Any]: ...

def data_load_scene(
    kind: str,
    root: str,
    *,
    downsample: int = 1,
    white_background: bool = True,
    world: bool = True,
    world_file: str | None = None,
    world_dir: str | None = None,
    eval_split: str = "test_or_val",
    cache: int = 0,
    train_every: int | None = None,
    test_every: int | None = None,
    images_dir: str | None = None,
    holdout_every: int | None = None,
) -> tuple[PosedImages, PosedImages, str | None]: ...
def data_world_map(
    c2w: Tensor, average_c2w: Sequence[Sequence[float]], scale: float, *, to_dataset: bool = True
) -> Tensor: ...
def data_split_unlabelled(
    test: PosedImages, fraction: float, seed: int = 0
) -> tuple[UnlabelledImages, PosedImages]: ...

# --- synthetic scene (pm_render::data::synthetic) -------------------------------------------
def synthetic_render(c2w: Tensor, intrinsics: Intrinsics) -> tuple[Tensor, Tensor, Tensor]:
    """(rgb [B,H,W,3], depth [B,H,W] Euclidean, z_depth [B,H,W]), float32, on c2w's device."""
def synthetic_intrinsics(width: int = 160, height: int = 120, fov_x_deg: float = 60.0) -> Intrinsics: ...
def synthetic_room() -> dict[str, Any]: ...
def synthetic_generate(
    *, seed: int = 0, intrinsics: Intrinsics | None = None, width: int = 160, height: int = 120,
    fov_x_deg: float = 60.0, train_sequences: int = 3, test_sequences: int = 1,
    frames_per_sequence: int = 100, jitter_m: float = 0.05, jitter_deg: float = 3.0,
) -> dict[str, Any]: ...
def synthetic_write_dataset(
    dir: str, *, seed: int = 0, intrinsics: Intrinsics | None = None, width: int = 160,
    height: int = 120, fov_x_deg: float = 60.0, train_sequences: int = 3, test_sequences: int = 1,
    frames_per_sequence: int = 100, jitter_m: float = 0.05, jitter_deg: float = 3.0,
) -> dict[str, Any]: ...

# --- NeRF-P models (pm_apr::model) ----------------------------------------------------------
NERF_BETA_MIN: float

class NerfModel:
    def __init__(
        self, *, width: int = 128, depth: int = 8, skip: int = 4, pos_freqs: int = 10,
        dir_freqs: int = 4, appearance_dim: int = 48, histogram_bins: int = 10,
        transient: bool = True, transient_dim: int = 16, pose_feature_dim: int = 256,
        field: str = "mlp", hash_levels: int = 16, hash_log2_table_size: int = 19,
        hash_features_per_level: int = 2, hash_base_resolution: int = 16,
        hash_max_resolution: int = 2048, hash_bound: float = 1.0,
        occupancy_resolution: int = 64, hash_pose_freqs: int = 3, dtype: str = "float32",
        device: str = "cpu",
    ) -> None: ...
    @property
    def config(self) -> dict[str, Any]: ...
    @property
    def dtype(self) -> str: ...
    @property
    def device(self) -> str: ...
    def variables(self, group: str) -> dict[str, Tensor]: ...
    def parameter_count(self, group: str) -> int: ...
    def set_trainable(self, group: str, trainable: bool) -> None: ...
    def load_variables(self, tensors: dict[str, Tensor]) -> None: ...
    def render_rays(
        self, origins: Tensor, directions: Tensor, histogram: Tensor, settings: Any, *,
        pose: bool = False,
    ) -> dict[str, Tensor | None]: ...
    def render_image(
        self, c2w: Tensor, intrinsics: Intrinsics, histogram: Tensor, settings: Any, *,
        chunk: int = 8192,
    ) -> tuple[Tensor, Tensor, Tensor]: ...
    def render_posemap(
        self, c2w: Tensor, intrinsics: Intrinsics, histogram: Tensor, settings: Any, *,
        stride: int = 16,
    ) -> Tensor: ...
    def set_deferred_table_grad(self, on: bool) -> None: ...
    def take_pending(self) -> list[tuple[Tensor, Tensor]]: ...
    def table_gradient(self, x01: Tensor, grad: Tensor) -> Tensor: ...
    def update_occupancy(
        self, *, step: float, decay: float = 0.95, alpha_threshold: float = 0.01,
        fraction: float = 1.0, seed: int = 0,
    ) -> float: ...
    def decode_pose(self, posemap: Tensor) -> Tensor: ...

def nerf_luminance_histogram(image: Tensor, bins: int = 10) -> Tensor: ...
def nerf_nerfw_loss(
    rgb_pred: Tensor, rgb_target: Tensor, *, beta: Tensor | None = None,
    transient_sigma: Tensor | None = None, lambda_u: float = 0.01,
) -> Tensor: ...

# --- APRNet (pm_apr::apr) -------------------------------------------------------------------
class AprNet:
    """Pose regressor + DFNet features: images [B,H,W,3] in [0,1] (H, W >= 32); backbone
    "vgg16" (torchvision names), "vgg16_bn" (torchvision names) or "compact" (small, batch
    norm); a bad name raises pmrs.ConfigError."""
    def __init__(
        self, *, feature_dim: int = 128, adapt_hidden: int = 64, feature_stride: int = 2,
        backbone: Literal["vgg16", "vgg16_bn", "compact"] = "vgg16",
        dtype: str = "float32", device: str = "cpu",
    ) -> None: ...
    @property
    def config(self) -> dict[str, Any]: ...
    @property
    def dtype(self) -> str: ...
    @property
    def device(self) -> str: ...
    def variables(self) -> dict[str, Tensor]: ...
    def trainable_variables(self) -> dict[str, Tensor]: ...
    def parameter_count(self) -> int: ...
    def set_trainable(self, trainable: bool) -> None: ...
    def load_variables(self, tensors: dict[str, Tensor]) -> None: ...
    def forward(
        self, images: Tensor, *, train: bool = False, features: bool = False
    ) -> tuple[Tensor, Tensor | None]:
        """(pose [B,12] row-major 3x4 c2w, features [B,3,feature_dim,H//s,W//s] or None)."""

# --- bridge tests -----------------------------------------------------------------------------
def _bridge_identity(x: Tensor) -> Tensor: ...
def _panic_for_test() -> None: ...
