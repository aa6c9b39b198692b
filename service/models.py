"""Pydantic models of the REST API (v1): requests, responses and errors, as published in the
OpenAPI schema.

All quantities are SI (m, N, N·m, rad). Vectors are JSON arrays: a position is ``[x, y, z]``,
a rotation is a 3×3 row-major matrix. Inputs are bounded (finite numbers, positions within
±1000 m) so that no request can drive the server into overflow.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

Num = Annotated[float, Field(allow_inf_nan=False)]
#: A finite input coordinate [m], bounded so that products stay finite.
Coord = Annotated[float, Field(allow_inf_nan=False, ge=-1e3, le=1e3)]
Vec3 = Annotated[list[Num], Field(min_length=3, max_length=3)]
Mat3 = Annotated[list[Vec3], Field(min_length=3, max_length=3)]
Mat4 = Annotated[list[Annotated[list[Num], Field(min_length=4, max_length=4)]], Field(min_length=4, max_length=4)]
Vec5 = Annotated[list[Num], Field(min_length=5, max_length=5)]


class Error(BaseModel):
    """Every 4xx/5xx body: a one-line message that names the field (when one is at fault)."""

    detail: str = Field(description="what is wrong, starting with the field's dotted path when a field is at fault")
    field: str | None = Field(
        None, description="dotted path of the offending field (e.g. object_pose.rotation), or null"
    )
    fitness: float | None = Field(
        None, description="plans from a capture refused for a poor match: the registration's fitness"
    )
    inlier_rmse_m: float | None = Field(
        None, description="plans from a capture refused for a poor match: the inlier RMSE [m]"
    )


class Health(BaseModel):
    status: Literal["ok"]


class Ready(BaseModel):
    status: Literal["ready"]
    parts: int = Field(description="part types in the database")
    schema_version: int


# ---------------------------------------------------------------------- parts and grasps


class Part(BaseModel):
    """One part type, as ``graspdb parts`` lists it (docs/contracts.md, Command line)."""

    model_config = ConfigDict(extra="allow")
    id: str
    source: Literal["mesh", "capture"]
    mass_kg: Num
    friction: Num
    stable_poses: int = Field(description="stable poses of the current grasp set")
    grasps: int = Field(description="grasps of the current grasp set")
    status: str = Field(description="pending | ok | failed")
    message: str | None = None
    part_in_world: Mat4 | None = Field(None, description="captures only: world from Σ_m, 4×4")
    covered_probability: Num | None = Field(
        None,
        description="the share of the ways the part lands that its stored stable poses cover (sum of their probabilities)",
    )
    mass_properties: Literal["solid", "estimated"] | None = Field(
        None,
        description="solid: centre of mass of the closed mesh as a uniform solid; estimated: an open mesh or a capture "
        "(the convex hull's centroid or the catalog's com_m)",
    )


class StablePose(BaseModel):
    stable_pose: int
    rotation: Mat3 = Field(description="world from Σ_m resting rotation (world +Z up)")
    probability: Num = Field(description="probability of landing in this pose, its symmetric twins included")
    symmetries: list[Mat3] = Field(
        [], description="rotations S of Σ_m taking each merged twin to this pose (R_twin = R_z(θ)·rotation·S)"
    )


class PartDetail(Part):
    poses: list[StablePose] = Field(description="the current version's stable poses, in pose order")


class Quality(BaseModel):
    model_config = ConfigDict(extra="allow")
    margin_N: Num = Field(description="V* = d_min [N]")
    xi_N: Num = Field(description="disturbance force the grasp resists, d_min·min σ [N]")
    sigma: Vec3
    resist_min_N: Num


class Pose(BaseModel):
    """A rigid transform x_to = rotation · x_from + position_m."""

    position_m: Vec3
    rotation: Mat3


class Finger(BaseModel):
    model_config = ConfigDict(extra="allow")
    contact_part_m: Vec3 = Field(description="contact point in Σ_m [m]")
    normal_part: Vec3 = Field(description="inward surface normal at the contact, in Σ_m")
    force_hand_N: Vec3 = Field(description="contact force in Σ_h [N]")
    joints: Vec5 = Field(description="q1..q5 [m, rad, rad, rad, m] (q1 and q5 prismatic)")
    torques_Nm: Annotated[list[Num], Field(min_length=4, max_length=4)] = Field(
        description="Jᵀf: torques of joints 2..4 [N·m], then the force of joint 5 [N]"
    )


class Robust(BaseModel):
    """The robust metric (jaxgrasp.robust): the grasp under the part's uncertainty model."""

    p_hold: Num = Field(ge=0, le=1, description="share of the samples that reach and hold (V* > 0)")
    p_hold_se: Num = Field(ge=0, description="standard error of p_hold, sqrt(p(1-p)/samples)")
    xi_q05_N: Num = Field(description="5th percentile of ξ over the samples (0 N for a sample that does not hold) [N]")
    samples: int = Field(ge=1, description="samples drawn")


class Grasp(BaseModel):
    """A grasp record, as stored and as served (docs/contracts.md, "The grasp record"), with its id in the database."""

    model_config = ConfigDict(extra="allow")
    grasp_id: int
    part_id: str
    stable_pose: int
    rank: int
    quality: Quality
    robust: Robust | None = Field(
        None,
        description="the robust metric; a pose's grasps are ranked by p_hold, then xi_q05_N (absent in older stores)",
    )
    object_in_hand: Pose = Field(description="maps Σ_m to Σ_h: x_h = rotation · x_m + position_m")
    gravity_hand_N: Vec3 = Field(description="m·g in Σ_h [N]")
    prismatic_m: Annotated[list[Num], Field(min_length=2, max_length=2)] = Field(description="q11 and q21 [m]")
    fingers: Annotated[list[Finger], Field(min_length=4, max_length=4)]
    clearance_m: float | None = Field(
        None,
        description="smallest clearance of the hand to the part and its stable pose's floor [m] (None: stored unchecked)",
    )
    hand_model: str
    created_at: str
    inputs_hash: str


# ---------------------------------------------------------------------- plans


class InputPose(BaseModel):
    """The observed object pose: the arm base frame from Σ_m (x_arm = rotation · x_m + position_m).
    The rotation must be orthonormal with det +1 (to 1e-6)."""

    model_config = ConfigDict(extra="forbid")
    position_m: Annotated[list[Coord], Field(min_length=3, max_length=3)]
    rotation: Annotated[list[Annotated[list[Annotated[float, Field(allow_inf_nan=False, ge=-2, le=2)]], Field(min_length=3, max_length=3)]],
                        Field(min_length=3, max_length=3)]  # fmt: skip


class CaptureRef(BaseModel):
    """A stereo capture folder (docs/contracts.md, "Stereo capture folder"), relative to the server's --capture-root."""

    model_config = ConfigDict(extra="forbid")
    folder: str = Field(min_length=1, max_length=4096)


class PlanRequest(BaseModel):
    """Exactly one of ``object_pose`` or ``capture``."""

    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"oneOf": [{"required": ["object_pose"]}, {"required": ["capture"]}]}
    )
    part_id: str = Field(max_length=200)
    # not nullable: absent means absent (the schema's oneOf says exactly one is given)
    object_pose: InputPose = Field(None, description="the observed pose (or give capture)")
    capture: CaptureRef = Field(None, description="a stereo capture to localize the part in (or give object_pose)")
    stable_pose: int | None = Field(
        None, ge=0, le=1_000_000, description="use this stable pose instead of the closest one"
    )


class Localization(BaseModel):
    fitness: float = Field(description="share of the scene points matched by the model (open3d ICP fitness)")
    inlier_rmse_m: float
    points: int = Field(description="scene points used")
    method: str | None = Field(
        None, description="stable-pose prior (yaw and x-y searched per stored pose, then ICP) or 6-DoF (FPFH + RANSAC)"
    )
    hypotheses: int | None = Field(None, description="resting hypotheses the prior scored")
    coverage: float | None = Field(None, description="share of the placed model's upward faces seen in the capture")


class SkippedGrasp(BaseModel):
    grasp_id: int
    clearance_m: float = Field(description="its hand's clearance to the captured scene [m] (below the margin)")
    floor_m: float | None = Field(None, description="its hand's clearance to the captured floor plane [m]")


class SceneCheck(BaseModel):
    """The planned hand against the captured scene (the bucket, other parts; the part left out)."""

    clearance_m: float = Field(
        description="smallest distance of the planned hand to a scene point [m] (the clearance used)"
    )
    floor_m: float | None = Field(
        None, description="the hand's clearance to the captured floor plane [m] (accepted down to margin_m - 1 mm)"
    )
    margin_m: float = Field(description="the smallest clearance accepted [m]")
    points: int = Field(description="scene points checked (the part's own points and the floor's left out)")
    skipped: list[SkippedGrasp] = Field(description="better-ranked grasps of the pose whose hand would hit the scene")


class QualityAtPose(BaseModel):
    margin_N: float = Field(description="V* at the observed gravity [N] (> 0: it holds)")
    xi_N: float = Field(description="ξ at the observed gravity [N]")
    tilt_deg: float


class Plan(BaseModel):
    """A pick plan (eq. (51)): hand_pose ∘ object_in_hand = object_pose."""

    grasp: Grasp
    hand_pose: Pose = Field(description="the arm base frame from Σ_h")
    contacts_arm_m: Annotated[list[Vec3], Field(min_length=4, max_length=4)] = Field(
        description="contacts in the arm base frame [m]"
    )
    joint_targets: Annotated[list[Vec5], Field(min_length=4, max_length=4)] = Field(description="fingers[i].joints")
    force_refs_N: Annotated[list[Vec3], Field(min_length=4, max_length=4)] = Field(
        description="fingers[i].force_hand_N, in Σ_h [N]"
    )
    object_pose: Pose = Field(description="the object pose used (as given, or as localized)")
    stable_pose: int
    tilt_deg: float = Field(description="angle between the observed up direction and the stable pose's, in Σ_m [deg]")
    localization: Localization | None = None
    scene_check: SceneCheck | None = Field(None, description="with a capture: the hand checked against the scene")
    quality_at_pose: QualityAtPose | None = Field(
        None, description="the grasp re-evaluated at the observed pose (beside the stored grasp.quality)"
    )
    timings_s: dict[str, float] | None = Field(None, description="seconds per stage of this plan")


# ---------------------------------------------------------------------- runs


class RunRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    catalog: str = Field(
        min_length=1, max_length=4096, description="path of a catalog YAML on the server, inside its --catalog-root"
    )
    max_poses: int = Field(4, ge=1, le=64)
    min_pose_probability: float = Field(0.01, ge=0.0, le=1.0, description="stable poses at least this likely are kept")
    candidates: int = Field(3000, ge=10, le=1_000_000)
    rank: Literal["robust", "nominal"] = Field("robust", description="order of each pose's grasps")
    executor: Literal["local", "ray"] = Field(
        "local", description="local: the server's machine; ray: the server's --ray-address cluster"
    )


class Run(BaseModel):
    id: int
    catalog: str
    status: Literal["running", "done", "failed", "cancelled"]
    parts_total: int
    parts_done: int
    parts_failed: int
    started_at: str
    finished_at: str | None = None
