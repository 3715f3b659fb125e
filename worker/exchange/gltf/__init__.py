"""glTF 2.0 importer (``.glb`` and ``.gltf``): plain ``json`` plus numpy accessor decoding.

The modules, in the order an import runs through them: :mod:`.reader` (the GLB container, the
JSON text, the loaders registered in :mod:`worker.exchange`), :mod:`.document` (validated JSON
and accessor access), then the phases of :mod:`.builder`: :mod:`.skeleton`, :mod:`.meshes` and
:mod:`.animations` (evaluated by :mod:`.sampling`).

Why not pygltflib: its ``GLTF2().load()`` builds a dataclass per JSON object and takes
0.35-1.4 s on the 2-3 MB shared GLBs (100-310 KB JSON chunks); ``json.loads`` plus numpy views
of the same accessors take 12-30 ms, 30-90x less (``bench/bench_gltf_reader.py`` measures
both). pygltflib also does not decode sparse accessors. The tests cross-check every decoded
array against pygltflib's parse.

What becomes of the file:

- **Skeleton**: every joint of every skin, plus nodes that sit between skin joints in the
  node tree, in one :class:`~worker.core.rig.Skeleton` (several roots allowed). Names are the
  node names, ``joint_<node index>`` for unnamed nodes. Root joints' rest transforms include
  the world transform of their non-joint ancestors (Blender's ``Armature`` with scale 0.01).
- **Bind transforms**: ``X @ inverse(inverseBindMatrices)`` -- from the IBMs, not the node rest
  pose, which can differ. The IBMs map mesh space to joint space but do not say where the
  bind pose stands in the scene: some files make them from the joints' world transforms
  (Blender's exporter: mannequiny, Michelle; ``X`` is identity), others relative to the skeleton's parent,
  leaving out the nodes above it (COLLADA2GLTF's Z-up -> Y-up ``matrix`` node in CesiumMan,
  an ``Armature`` at -90 degrees X and scale 0.01 or 100). ``X`` is the spec's skinning matrix
  ``world(r) @ IBM(r)`` of the skin's root joint ``r`` in the rest pose (every ancestor
  included; the root with the most joints when there are several, with a note if they
  disagree), which is how Blender's importer places the bind pose: the bind pose then stands
  where the file's rest pose does, upright and at the file's size (a uniform scale there goes
  to ``meters_per_unit`` in :func:`~worker.core.rig.normalize_unit_scale`). Any ``X`` skins
  exactly as the spec does (``world(j, t) @ inverse(bind(j)) @ X == world(j, t) @ IBM(j)``);
  ``X`` only decides where capsules are fitted and what ``Mesh.bind_points`` returns. A joint
  listed by several skins keeps the first skin's bind; a later skin whose bind matrices differ
  from the kept ones by one common transform gets that transform as its meshes' ``geom_bind``
  (exact); otherwise a warning says so.
- **Meshes**: each primitive of a skinned mesh node (primitives sharing one vertex buffer are
  merged) becomes a :class:`~worker.core.rig.Mesh` in the space the inverse bind matrices
  expect, ``geom_bind`` = the skin's ``X``; the skinned node's own transform and its ancestors
  play no part (the glTF spec ignores them).
  All ``JOINTS_n`` / ``WEIGHTS_n`` sets are kept (non-zero influences first, columns that
  are zero everywhere dropped). An unskinned mesh under a joint is bound rigidly to the
  nearest joint with ``geom_bind = bind(joint) @ (joint -> node, rest pose)``, which is the
  node's world transform when bind and rest agree and keeps the mesh on its joint when they
  do not; other unskinned meshes are left out with ``SKIN_UNUSED_MESH``. Morph targets are
  ignored; POINTS / LINES primitives are left out with a warning; strips and fans become
  triangles.
- **Animations**: translation / rotation / scale channels (LINEAR, STEP, CUBICSPLINE) are
  resampled to a fixed rate: the lowest of 24, 25, 30, 48, 50, 60, 90, 100, 120 fps whose frame
  grid (anchored at time 0, else at the clip's first key) holds every key time, so every key
  is sampled exactly; otherwise the finest key spacing rounded up, clamped to 24-120 fps.
  STEP keys therefore become one-frame ramps; CUBICSPLINE curves are evaluated at every frame.
  ``start_frame`` is fractional when the grid is anchored at a first key off the time-0 grid
  (Blender clips starting at 1/30 s with 24 fps keys: 0.8). Root joints' samples include their
  non-joint ancestors, animated or not (``decompose(A(t) @ L(t))``). Morph-target
  ``weights`` channels are ignored (a note says so).

Only the default scene's mesh nodes are read (all nodes if the file has no scenes); joints are
taken from every skin. Everything read from the file is validated; any problem raises
:class:`CapfitError` with an ``IMPORT_...`` or ``SKIN_...`` code and a JSON pointer
(``/accessors/3``, ``/meshes/0/primitives/0/attributes/JOINTS_0``).
"""
