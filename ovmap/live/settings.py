"""The ``live:`` node of ``ovmap-live``'s config (``conf/live.yaml``), declared once.

``ovmap.config.live_schema`` builds the node's structured-config schema from ``LiveSettings``
(its fields, types and defaults) and adds ``cloud`` (``VoxelCloud``'s schema) and ``mesh``
(``TSDFMesh``'s); ``ovmap.live.cli.open_live`` checks the node's bounds against the same fields
(``ovmap.config.check_fields_of``) before anything is built.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ovmap.utils.params import AtLeastOne, Count, Metres


@dataclass(frozen=True)
class LiveSettings:
    """What a live run streams and reports (the ``live:`` node, less ``cloud`` and ``mesh``).

    Attributes:
        scene: the dataset's scene to stream; None = its first.
        prior: lift onto the dataset's cloud or mesh; False = grow the cloud from the frames.
        max_frames: stop after this many frames; None = the whole stream.
        snapshot_every: frames between map snapshots (``<run>/live/latest.npz``); 0 = the final
            map only.
        queries: texts answered at every snapshot (needs ``embed=clip``).
        top_k: hits per query.
        carry_distance: no prior: ground-truth points farther than this from the grown cloud
            are "unseen" (metres).
        mesh_carry: no prior with a grown mesh: a mesh vertex farther than this from the cloud
            joins no group (metres); None = 1.5 voxels.
    """

    scene: str | None = None
    prior: bool = True
    max_frames: AtLeastOne | None = None
    snapshot_every: Count = 25
    queries: list[str] = field(default_factory=list)
    top_k: AtLeastOne = 3
    carry_distance: Metres = 0.05
    mesh_carry: Metres | None = None
