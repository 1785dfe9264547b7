"""The prior's configuration (saved inside every prior checkpoint) and its training settings."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..fields.voxel_field import GridConfig


#: Vertices per side of the predicted cube (the network runs at its own grid, 32; the colour and
#: depth evidence is lifted at this one, :meth:`voxfuse.prior.model.PriorNet.forward`). On 9 held-out
#: procedural objects
#: (3 RGB-D views) F@1 % was 0.291 at 32, 0.403 at 128 with the trained truncation and 0.51 with
#: :data:`~voxfuse.prior.model.FINE_TRUNCATION_VOXELS`; 160 gave no more (0.509).
OUTPUT_GRID = 128


@dataclass
class PriorConfig:
    """The network and the grid it predicts.

    The predicted grid is a cube of ``grid`` vertices per side around the input cameras' common
    look-at point, of side ``box_ratio`` times their median distance to it (see
    :func:`voxfuse.prior.predict.prior_box`); ``reference_distance`` (scene units) stands in for
    that distance when one view cannot give it. Input views are resized to ``image_size`` pixels
    on their longest side. ``field`` holds the decoder sizes, density shift and sample spacing of
    the :class:`~voxfuse.fields.voxel_field.VoxelField` that the prediction becomes.
    """

    grid: int = 32
    box_ratio: float = 0.65
    reference_distance: float = 1.6
    image_size: int = 128
    strides: tuple[int, ...] = (4, 8, 16)
    feature_channels: int = 16  # per encoder scale, after a learned 1x1 projection
    width: int = 24  # channels of the 3D network at full resolution (x2 at 1/2, x2.67 at 1/4)
    truncation_voxels: float = 3.0  # depth evidence: signed distances are truncated at this many voxels
    init_alpha: float = 0.02  # step opacity of the untrained network's output (gradients need some)
    pretrained: bool = True
    frozen: bool = False
    # Each encoder map normalised per image, (f - mean) / std over its channels and pixels, before the
    # 1x1 projection: ImageNet's maps have a std of 8-12, a randomly initialised encoder's 1e-5 to 1e-2
    # (docs/benchmarks.md, "Pretrained encoder against a random initialisation").
    feature_norm: bool = False
    field: GridConfig = dataclasses.field(default_factory=GridConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PriorConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        rest = {k: v for k, v in d.items() if k in known and k != "field"}
        if "strides" in rest:
            rest["strides"] = tuple(rest["strides"])
        return cls(field=GridConfig(**d.get("field", {})), **rest)


@dataclass
class PriorTrainConfig:
    """The training loop over a dataset of objects. A step draws ``batch`` objects (shared out
    over the data-parallel processes); each object gets between 1 and ``views`` input views
    (RGB-D, or RGB only with probability ``rgb_only_prob``) and ``rays`` random target pixels from
    ``target_views`` other views."""

    dataset: str = ""
    max_steps: int = 1000
    max_minutes: float | None = None
    batch: int = 2
    views: int = 3
    target_views: int = 4
    rays: int = 1024
    rgb_only_prob: float = 0.3
    lr: float = 1e-3
    lr_encoder: float = 1e-4
    lr_final_ratio: float = 0.1  # exponential decay to this fraction at the end of the budget (steps or minutes)
    mask_weight: float = 0.5  # (opacity - mask)^2, masks are training targets only
    depth_weight: float = 0.1  # L1 on z-depth (metres) where the target has depth
    grad_clip: float = 1.0
    seed: int = 0
    checkpoint_every_s: float = 60.0
    device: str = "cpu"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PriorTrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})

