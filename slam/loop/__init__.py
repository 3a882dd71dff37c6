"""Loop closure building blocks: appearance retrieval over keyframes and metric relocalization.

- ``retrieval``: the ``LoopDetector`` interface and its weight-free default ``OrbBowDetector``.
- ``relocalize``: the verified pose of the current frame relative to a candidate keyframe.
- ``features``: the ORB features both share (a keyframe's are extracted once).
"""
from slam.loop.features import FrameFeatures, OrbParams, extract_orb
from slam.loop.relocalize import RelocalizationParams, RelocalizationResult, match_orb, overlap_scores, relocalize
from slam.loop.retrieval import LoopDetector, OrbBowDetector, RetrievalCandidate, RetrievalParams

__all__ = [
    "FrameFeatures",
    "LoopDetector",
    "OrbBowDetector",
    "OrbParams",
    "RelocalizationParams",
    "RelocalizationResult",
    "RetrievalCandidate",
    "RetrievalParams",
    "extract_orb",
    "match_orb",
    "overlap_scores",
    "relocalize",
]
