"""One catalogue of issue codes, in the manner of glTF-Validator.

Every problem capfit reports, fatal or not, is an :class:`Issue` whose ``code`` is a key of
:data:`CATALOGUE`. Codes are stable: tools and scripts match on them. Families:

- ``IMPORT_`` reading the input file (I/O, format, loader crashes);
- ``SKIN_`` the skin / skeleton data inside an otherwise readable file;
- ``PROFILE_`` bone profiles; ``OVERRIDE_`` per-asset overrides;
- ``FIT_`` capsule fitting; ``USD_`` writing / validating the stage;
- ``JOB_`` queue and API; ``QA_`` fit-quality checks; ``CLIP_`` the default clip.

Fatal problems are raised as :class:`CapfitError` (which carries an :class:`Issue`);
survivable ones are collected into the report. This module has no dependencies.
"""

from __future__ import annotations

import enum
import string
from dataclasses import dataclass, field
from typing import Any


class Severity(enum.StrEnum):
    ERROR = "error"
    WARNING = "warning"
    INFO = "info"

    @property
    def rank(self) -> int:
        return {"error": 2, "warning": 1, "info": 0}[self.value]


@dataclass(frozen=True)
class IssueType:
    code: str
    severity: Severity
    template: str
    """A ``str.format`` template; its fields are the issue's ``args``."""

    def fields(self) -> set[str]:
        return {name for _, name, _, _ in string.Formatter().parse(self.template) if name}


def _types(*rows: tuple[str, Severity, str]) -> dict[str, IssueType]:
    return {code: IssueType(code, sev, tmpl) for code, sev, tmpl in rows}


E, W, I = Severity.ERROR, Severity.WARNING, Severity.INFO  # noqa: E741

CATALOGUE: dict[str, IssueType] = _types(
    # --- reading files ---------------------------------------------------------------------
    ("IMPORT_FILE_NOT_FOUND", E, "no such file: {path}"),
    ("IMPORT_NOT_A_FILE", E, "not a regular file: {path}"),
    ("IMPORT_EMPTY_FILE", E, "file is empty"),
    ("IMPORT_UNSUPPORTED_FORMAT", E, "no importer for suffix '{suffix}' (supported: {supported})"),
    ("IMPORT_FORMAT_MISMATCH", E, "content does not look like {expected}: {detail}"),
    ("IMPORT_PARSE_FAILED", E, "could not parse file: {detail}"),
    ("IMPORT_TRUNCATED", E, "file is truncated: {detail}"),
    ("IMPORT_UNSUPPORTED_FEATURE", E, "unsupported feature: {detail}"),
    ("IMPORT_LOADER_CRASHED", E, "the loader process died ({detail}); the file is probably corrupt"),
    ("IMPORT_LOADER_TIMEOUT", E, "the loader took longer than {seconds} s"),
    ("IMPORT_LOADER_UNAVAILABLE", E, "the {loader} loader is not installed: {hint}"),
    ("IMPORT_LIMIT_EXCEEDED", E, "{what} is {value}, over the limit of {limit}"),
    ("IMPORT_BAD_REFERENCE", E, "{detail}"),
    ("IMPORT_NON_FINITE", E, "{what} contains NaN or infinite values"),
    ("IMPORT_UNSAFE_ARCHIVE", E, "unsafe archive: {detail}"),
    ("IMPORT_REFERENCE_OUTSIDE_ROOTS", E,
     "the file names the layer or clip '{asset}', which is outside {folder}; "
     "only layers inside the file's own folder (or package) or an asset root are read"),
    # --- glTF (worker/exchange/gltf; pointer: a JSON pointer) ------------------------------
    ("IMPORT_GLTF_DERIVED_BINDS", I,
     "{count} joint nodes are not listed by any skin but sit between skin joints; their bind "
     "transform is derived from the rest pose"),
    ("IMPORT_GLTF_DUPLICATE_JOINT_NAMES", I,
     "{count} joint names are used more than once; joint paths are made unique"),
    ("IMPORT_GLTF_SKIN_BIND_MISMATCH", W,
     "skin {skin} shares joints with an earlier skin but has other inverse bind matrices; the "
     "earlier skin's bind transforms are kept, so this skin's meshes deform approximately "
     "(mismatch {mismatch})"),
    ("IMPORT_GLTF_SKIN_BIND_OFFSET", I,
     "skin {skin}'s bind matrices differ from an earlier skin's by one transform; it is used as "
     "the mesh bind transform"),
    ("IMPORT_GLTF_ROOTS_OFF_BIND_POSE", I,
     "the root joints of skin {skin} do not all stand at their bind pose in the rest pose; the "
     "bind pose is placed by root node {node}"),
    ("IMPORT_GLTF_PRIMITIVE_NOT_TRIANGLES", W, "primitive mode {mode} has no triangles; left out"),
    ("IMPORT_GLTF_PRIMITIVE_NO_POSITION", W, "primitive has no POSITION; left out"),
    ("IMPORT_GLTF_MORPH_TARGETS_IGNORED", I, "morph targets are ignored; the base shape is used"),
    ("IMPORT_GLTF_MORPH_WEIGHTS_IGNORED", I, "morph target weight channels are ignored"),
    ("IMPORT_GLTF_CHANNEL_PATH_UNKNOWN", I, "animation channel path {path} is not read"),
    ("IMPORT_GLTF_ANIMATION_UNUSED", I, "animation {name} moves no joint; left out"),
    ("IMPORT_GLTF_JOINT_SHEAR", W,
     "a joint transform has shear (non-uniform scale under rotation), which joint TRS "
     "animation cannot hold; animated joints lose the shear"),
    # --- FBX (worker/exchange/fbx.py; pointer: the node, joint or mesh) ----------------------
    ("IMPORT_FBX_SCENE", I, "FBX {version} {encoding}; {unit} m units converted to metres, Y up"),
    ("IMPORT_FBX_INHERIT_MODE_APPROXIMATED", W,
     "node transforms do not compose like plain matrices (off by {error}); transform inherit "
     "modes are approximated"),
    ("IMPORT_FBX_SKIN_BIND_MISMATCH", W,
     "skins disagree on this joint's bind matrix (by {mismatch}); the first skin's is used"),
    ("IMPORT_FBX_DEGENERATE_FACES", W, "{count} faces with fewer than 3 vertices left out"),
    ("IMPORT_FBX_EXTRA_SKIN_DEFORMERS", W, "{count} skin deformers; only the first ({name}) is used"),
    ("IMPORT_FBX_SKINNING_METHOD", W,
     "skin uses {method} skinning; imported as linear blend skinning"),
    ("IMPORT_FBX_EMPTY_CLUSTER", W, "empty skin cluster without a bone"),
    ("IMPORT_FBX_BAD_FRAME_RATE", W, "frame rate {fps} is not usable; 24 fps assumed"),
    # --- USD input (worker/exchange/usd.py; pointer: a prim path) ----------------------------
    ("IMPORT_USD_DIAGNOSTIC", W, "usd-core: {detail}"),
    ("IMPORT_USD_MORE_DIAGNOSTICS", W, "{count} more usd-core warnings"),
    ("IMPORT_USD_SKELETON", I, "skeleton {path}"),
    ("IMPORT_USD_SKEL_ROOT", I, "skel root {path}"),
    ("IMPORT_USD_SKINNED_NOT_MESH", I, "skinned {type} prim is not a Mesh; left out"),
    ("IMPORT_USD_NO_SKELETON_RELATIONSHIP", W,
     "mesh has skin influences but no skel:skeleton relationship; left out"),
    ("IMPORT_USD_NOT_UNDER_SKEL_ROOT", W,
     "mesh is bound to a skeleton but is not under a SkelRoot (UsdSkel does not skin it); left "
     "out"),
    ("IMPORT_USD_SKELETON_LEFT_OUT", I,
     "skeleton {path} left out ({points} bound points; {chosen} has {chosen_points})"),
    ("IMPORT_USD_JOINT_NAMES_MISMATCH", W,
     "jointNames has {names} entries for {count} joints; using the joint tokens"),
    ("IMPORT_USD_NO_REST_TRANSFORMS", I, "no restTransforms; rest pose = bind pose"),
    ("IMPORT_USD_MESH_NO_POINTS", W, "bound mesh has no points; left out"),
    ("IMPORT_USD_INCONSISTENT_FACES", W,
     "faceVertexCounts/faceVertexIndices are inconsistent; faces dropped"),
    ("IMPORT_USD_SKINNING_METHOD", W, "skinningMethod '{method}' is read as classic linear blending"),
    ("IMPORT_USD_BLEND_SHAPES_IGNORED", I, "blend shapes are ignored"),
    ("IMPORT_USD_ANIMATION_SOURCE", I, "animation source {path}"),
    ("IMPORT_USD_ANIMATION_JOINTS_MISMATCH", I,
     "SkelAnimation left out: its joints are not those of the skeleton{missing}"),
    ("IMPORT_USD_JOINT_SHEAR", W, "joint transforms have shear; TRS differs by {error}"),
    # --- skin data ---------------------------------------------------------------------------
    ("SKIN_NO_SKELETON", E, "the file has no skeleton (no joints)"),
    ("SKIN_NO_SKINNED_MESH", E, "the file has no mesh bound to the skeleton"),
    ("SKIN_JOINT_INDEX_OUT_OF_RANGE", E, "joint index {index} out of range (skeleton has {count} joints)"),
    ("SKIN_NEGATIVE_WEIGHT", E,
     "negative skin weight {value} (below -{tolerance}; weights down to it are clamped to 0)"),
    ("SKIN_NEGATIVE_WEIGHT_CLAMPED", W,
     "{count} slightly negative skin weights (down to {worst}, tolerance -{tolerance}) clamped "
     "to 0"),
    ("SKIN_ZERO_WEIGHTS", E,
     "{count} of the mesh's {total} vertices have all-zero skin weights (more than half)"),
    ("SKIN_UNWEIGHTED_VERTICES", W,
     "{count} vertices have no skin weight (meshes {meshes}); bound rigidly to {joints} and "
     "left out of fitting"),
    ("SKIN_WEIGHTS_NOT_NORMALIZED", I, "{count} vertices had weights not summing to 1 (renormalized)"),
    ("SKIN_INFLUENCE_SHAPE", E, "influence arrays have shape {shape}, expected {expected}"),
    ("SKIN_SKELETON_CYCLE", E, "the joint hierarchy has a cycle"),
    ("SKIN_BAD_JOINT_TOPOLOGY", E, "bad joint list: {detail}"),
    ("SKIN_BAD_BIND_TRANSFORM", E, "bind transform is singular or not finite"),
    ("SKIN_MISSING_BIND_TRANSFORM", I, "{count} joints had no bind matrix; derived from rest pose"),
    ("SKIN_UNUSED_MESH", I, "mesh is not bound to the skeleton; left out"),
    # --- profiles ------------------------------------------------------------------------------
    ("PROFILE_NOT_FOUND", E, "no profile named or at '{name}' (known: {known})"),
    ("PROFILE_SYNTAX", E, "malformed profile: {detail}"),
    ("PROFILE_UNKNOWN_TYPE", E, "unknown character type '{type}' (known: {known})"),
    ("PROFILE_UNKNOWN_BONE", E, "bone '{bone}' is not in the skeleton; closest: {suggestions}"),
    ("PROFILE_BONE_NAMESPACE", W, "bone '{bone}' matched skeleton joint '{joint}' ignoring namespaces"),
    ("PROFILE_NOT_A_CHAIN", E, "'{head}' and '{tail}' are not on one ancestor chain"),
    ("PROFILE_MISSING_REQUIRED_PART", E, "required part '{part}' of type {type} is missing"),
    ("PROFILE_DUPLICATE_PART", E, "part '{part}' is defined more than once"),
    ("PROFILE_AUTO_CHOICE", I, "profile '{profile}' chosen: {reason}"),
    ("PROFILE_NO_MATCH", E, "no shipped profile matches this skeleton: {detail}"),
    ("PROFILE_AMBIGUOUS_BONE", E, "bone '{bone}' matches several joints ignoring namespaces: {candidates}"),
    ("PROFILE_AUTO_BONES_FALLBACK", W,
     "no shipped profile matches ({detail}); parts generated from the skeleton (auto-bones)"),
    # --- overrides -------------------------------------------------------------------------------
    ("OVERRIDE_SYNTAX", E, "malformed overrides: {detail}"),
    ("OVERRIDE_NOT_FOUND", E, "no overrides file at '{path}'"),
    ("OVERRIDE_UNKNOWN_PART", E, "override names part '{part}', which the profile does not have"),
    ("OVERRIDE_UNKNOWN_BONE", E, "override names bone '{bone}', not in the skeleton; closest: {suggestions}"),
    ("OVERRIDE_APPLIED", I, "{detail}"),
    # --- fitting ---------------------------------------------------------------------------------
    ("FIT_NO_VERTICES", E, "part '{part}' has no member vertices; no collider written"),
    ("FIT_TOO_FEW_VERTICES", W, "part '{part}' has only {count} member vertices (fewer than {minimum})"),
    ("FIT_MEMBERSHIP_FALLBACK", I,
     "part '{part}' has {count} vertices of its own segment (fewer than {minimum}); fitted "
     "with {rule} membership ({members} vertices)"),
    ("FIT_DEGENERATE_SEGMENT", W, "part '{part}' has a zero-length segment; fitted as a sphere"),
    ("FIT_RADIUS_NOT_POSITIVE", E, "part '{part}' fitted radius {radius} is not positive"),
    ("FIT_BAD_PART", E, "part '{part}' cannot be fitted: {detail}"),
    ("FIT_AUTO_PARTS", I,
     "auto-bones: {count} parts from {joints} joints ({merged} merged, {skipped} skipped; "
     "minimum bone size {min_size})"),
    ("FIT_AUTO_MERGED", I, "bone '{bone}' merged into part '{part}': {reason}"),
    ("FIT_AUTO_SKIPPED", I, "bone '{bone}' skipped: {reason}"),
    ("FIT_END_PART", I,
     "part '{part}' is an end part ({why}): its capsule runs along its vertices to their extent "
     "({length} of the height long, radius {before} -> {radius} of the height; {added} vertices "
     "of bones without a part added, {left_out} on mesh pieces off its bone left out)"),
    ("FIT_FLAT_PART", I,
     "part '{part}' is flat ({thickness} of the height thick, spread ratio {ratio}): radius "
     "bounded by its thickness, {before} -> {radius} of the height"),
    ("FIT_RECENTRED", I,
     "part '{part}' is flattened and its bone runs off the middle of its vertices: the capsule "
     "moves {offset} of the height across to their middle (still bound to its joint), radius "
     "{before} -> {radius} of the height"),
    ("FIT_COARSE_PART", I,
     "part '{part}' has too few vertices around its bone to sample its surface (a box's "
     "corners): radius measured over points on its own faces, {before} -> {radius} of the "
     "height"),
    ("FIT_AXIAL_SHIFT", I,
     "part '{part}': its vertices lie mostly beyond its segment's ends (skin weights a bone "
     "off the skeleton): the capsule moves {offset} of the height along its bone, radius "
     "{before} -> {radius} of the height"),
    ("FIT_FLAT_SHEET_STRIPS", I,
     "part '{part}' is an open sheet of {vertices} vertices, flat ({thickness} of the height "
     "thick, spread ratio {ratio}): {count} strips along it ({parts}), radius {before} -> "
     "{radius} of the height; their coverage is measured over {samples} points on its faces, "
     "not its vertices (its corners, which no strip holds)"),
    ("FIT_FLAT_PART_SPLIT", I,
     "part '{part}' is flat ({thickness} of the height thick, spread ratio {ratio}): radius "
     "bounded by its thickness ({before} -> {radius} of the height), split into {count} "
     "capsules across it ({parts})"),
    ("FIT_MIRROR_POOLED", I,
     "{count} mirrored pairs of parts fitted with one radius each, the member-weighted mean "
     "of the two sides (their radii differed by at most {difference}, between '{part}' and "
     "'{mirror}': the noise of the skin weights)"),
    # --- USD ---------------------------------------------------------------------------------------
    ("USD_WRITE_FAILED", E, "could not write {path}: {detail}"),
    ("USD_VALIDATION", W, "{validator}: {detail}"),
    ("USD_VALIDATION_ERROR", E, "the written stage fails {validator}: {detail}"),
    ("USD_RAGDOLL", I,
     "ragdoll: {bodies} bodies, {joints} joints ({detail}), {filtered} filtered pairs, {mass} kg"),
    ("USD_RAGDOLL_FREE_BODY", W,
     "ragdoll part '{part}' has no body to hang from within reach; it is a free body"),
    ("USD_RAGDOLL_MASS", I,
     "ragdoll mass {mass} kg by rule {rule}; mesh volume x {density} kg/m3 = {mesh_mass} kg"
     "{detail}"),
    ("USD_RAGDOLL_HINGE_GUESSED", W,
     "ragdoll hinge '{part}' is straight at bind and the character's forward side is unknown: "
     "it bends both ways ({lower}..{upper} deg)"),
    # --- clips (worker/core/clips.py) ---------------------------------------------------------
    ("CLIP_DEFAULT", I, "default clip '{clip}': {reason}"),
    ("CLIP_STATIC", I, "no joint moves in clip '{clip}'; it is not chosen as the default clip"),
    ("CLIP_UNKNOWN", E, "no clip named '{clip}' in the file (clips: {clips})"),
    # --- jobs / API --------------------------------------------------------------------------------
    ("JOB_BAD_REQUEST", E, "{detail}"),
    ("JOB_PATH_OUTSIDE_ROOTS", E, "path '{path}' is outside the configured asset roots"),
    ("JOB_PATH_INVALID", E, "{what} path '{path}' cannot be used: {detail}"),
    ("JOB_UNAUTHORIZED", E, "missing or wrong bearer token"),
    ("JOB_UPLOAD_TOO_LARGE", E, "upload is {size} bytes, over the limit of {limit}"),
    ("JOB_NOT_FOUND", E, "no job with id {id}"),
    ("JOB_NOT_CANCELLABLE", E, "job {id} is {state}; only queued jobs can be cancelled"),
    ("JOB_TIMEOUT", E, "job exceeded its time limit of {seconds} s"),
    ("JOB_STORAGE", E, "storage error: {detail}"),
    ("JOB_INTERNAL", E, "internal error: {detail}"),
    ("JOB_CONFIG", E, "bad configuration: {detail}"),
    ("JOB_UNAVAILABLE", E, "the job store or broker is unreachable: {detail}"),
    ("JOB_WORKER_LOST", E, "the worker process died {count} times while running this job"),
    ("JOB_REQUEUED", W, "queued again by the sweeper: {reason}"),
    ("JOB_RESULT_REUSED", I, "an identical check-in was already fitted; its result is reused"),
    ("JOB_INPUT_CHANGED", E,
     "the input changed after check-in (sha256 {expected} then, {actual} now); check it in again"),
    ("JOB_NOT_REVIEWABLE", E, "job {id} is {state} and has no fitted asset to review"),
    # --- fit quality (worker/core/qa/; thresholds: profile "# qa.<name>: value" lines) ---------
    ("QA_LOW_COVERAGE", W,
     "part '{part}': only {inside} of its vertices are inside the capsule (minimum {minimum})"),
    ("QA_OUTSIDE_FAR", W, "part '{part}': vertices stick out {p90_rel} radii at p90 (maximum {maximum})"),
    ("QA_CAPSULE_MISSES_PART", E,
     "part '{part}': the capsule misses its vertices ({inside} inside, the median one "
     "{p50_rel} radii outside)"),
    ("QA_OVERLAP", W,
     "parts '{part}' and '{other}' (not adjacent) overlap {depth_rel} radii deep at bind pose "
     "(maximum {maximum})"),
    ("QA_ANIMATION_OUTSIDE", W,
     "part '{part}': in clip '{clip}' frame {frame} vertices stick out {p90_rel} radii at p90 "
     "({bind_p90_rel} at bind pose; growth maximum {maximum})"),
    ("QA_ANIMATION_OVERLAP", W,
     "parts '{part}' and '{other}' (not adjacent) overlap {depth_rel} radii deep in clip "
     "'{clip}' frame {frame} (maximum {maximum})"),
    ("QA_ASYMMETRIC", W,
     "mirrored parts '{part}' and '{other}' differ: radius ratio {radius_ratio}, length ratio "
     "{length_ratio} (maximum {maximum})"),
    ("QA_CAPSULE_OUTSIDE_MESH", W,
     "part '{part}': {share} of the capsule is outside the mesh (maximum {maximum}); too fat?"),
    ("QA_MISSING_PART", W, "part '{part}' has no collider: {why}"),
    ("QA_VOLUME_RATIO", W, "colliders have {ratio} times the mesh volume (expected {minimum}..{maximum})"),
    ("QA_FAILED", W, "fit QA could not run (the colliders are written): {detail}"),
    ("QA_PREVIEW_FAILED", W, "the preview pictures could not be drawn: {detail}"),
    ("QA_ORIENTATION", W,
     "the character seems to lie {how}: its spine ({hips} -> {chest}) is {tilt} degrees from "
     "the up axis {up} and no leg runs down (up extent {up_extent} m, horizontal "
     "{horizontal} m); wrong up axis or a lost node rotation?"),
    ("QA_UNUSUAL_SIZE", I,
     "the character measures {size} m along its largest extent ({height} m along the up axis "
     "{up}); expected {minimum}..{maximum} m: wrong units or scale?"),
    ("QA_CAPSULE_OVERSIZE", W,
     "part '{part}': capsule radius {radius} m is {share} of the body's largest extent "
     "{extent} m (maximum {maximum})"),
    ("QA_VOLUME_ESTIMATED", I,
     "mesh volume estimated on a voxel grid (pitch {pitch} m): {why}"),
    ("QA_NO_ENCLOSED_VOLUME", I,
     "the mesh encloses no volume (an open sheet: {share} of its voxel solid lies beyond its "
     "surface, under {minimum}): capsule shares outside the mesh and the volume ratio are "
     "reported but not checked"),
)


@dataclass(frozen=True)
class Issue:
    """One reported problem: a catalogue code, its filled message, and where it is."""

    code: str
    message: str
    severity: Severity
    pointer: str = ""
    """Where: a bone name, a prim path, a glTF JSON pointer, ``line 3`` of a profile..."""
    file: str = ""
    args: dict[str, Any] = field(default_factory=dict)

    def line(self) -> str:
        """The one-line terminal form: ``CODE: message (file: pointer)``."""
        where = ", ".join(p for p in (self.file, self.pointer) if p)
        return f"{self.code}: {self.message}" + (f" [{where}]" if where else "")

    def to_dict(self) -> dict[str, Any]:
        return {
            "code": self.code,
            "severity": self.severity.value,
            "message": self.message,
            "pointer": self.pointer,
            "file": self.file,
        }


DETAIL_CHARS = 400
"""Longest ``detail`` shown in an issue's message (the full text stays in ``args``)."""


def _shorten(value: Any) -> Any:
    if not isinstance(value, str):
        return value
    text = " ".join(value.split())
    if len(text) <= DETAIL_CHARS:
        return text
    return f"{text[:DETAIL_CHARS]}… ({len(text) - DETAIL_CHARS} more characters)"


def issue(code: str, pointer: str = "", file: str = "", **args: Any) -> Issue:
    """Build an :class:`Issue` from the catalogue; unknown codes are a programming error."""
    kind = CATALOGUE[code]
    missing = kind.fields() - args.keys()
    if missing:
        raise KeyError(f"{code} needs {sorted(missing)}")
    # One issue is one terminal line: fold any newlines a library put into a detail, and cut
    # a library's message that repeats itself (pxr reports every failed write) to its start.
    shown = {k: _shorten(v) if k == "detail" else v for k, v in args.items()}
    message = " ".join(kind.template.format(**shown).split())
    return Issue(code, message, kind.severity, " ".join(pointer.split()), file, dict(args))


class CapfitError(Exception):
    """A fatal, coded problem. ``str(err)`` is the one-line terminal form."""

    def __init__(self, code: str, pointer: str = "", file: str = "", **args: Any) -> None:
        self.issue = issue(code, pointer, file, **args)
        super().__init__(self.issue.line())

    @property
    def code(self) -> str:
        return self.issue.code

    def with_file(self, file: str) -> CapfitError:
        """The same error, naming ``file`` if it did not name one yet."""
        if self.issue.file:
            return self
        return CapfitError(self.issue.code, self.issue.pointer, file, **self.issue.args)


def worst(issues: list[Issue]) -> Severity | None:
    return max((i.severity for i in issues), key=lambda s: s.rank, default=None)


def has_errors(issues: list[Issue]) -> bool:
    return any(i.severity is Severity.ERROR for i in issues)
