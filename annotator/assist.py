"""Labels the machine offers on one scan, for a person to keep or to name.

- ``prelabels``: a trained pre-label model's labels (``annotator.prelabel``), each geometric
  cluster given the class the model gives at least half of it (as batch auto-labelling does),
  else zero-shot proposals (``annotator.proposals``): the ground split by kind of surface, the rest as
  clusters (SAM-trimmed when the segmenter is SAM), each named by the suggestions of the
  scan's labels once two classes are labelled (``Session.suggest``), else the ground by the
  ontology's ground classes and the rest left for a person to name;
- ``carried_objects``: after labels were carried onto a scan (``Workspace.propagate_next``),
  each carried thing prompts SAM (click + box) on that scan, so it comes back as the whole
  object with its class and instance, for a person to accept.

UI-free: ``Workspace.prelabel`` and ``Workspace.carried_objects`` call these for the app's
Pre-label and Propagate buttons.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple, Optional

import numpy as np
import numpy.typing as npt

from .backprojection import backproject
from .core.ontology import Ontology
from .session import Session

if TYPE_CHECKING:
    from .proposals import ProposalConfig


@dataclass(frozen=True)
class Prelabels:
    """Pre-labels of one scan.

    Attributes:
        labels: (N,) packed labels, the scan's accepted labels kept.
        to_name: point indices of each proposal of unknown class, for a person to name.
        source: where they come from ("model NAME" or "zero-shot proposals").
    """

    labels: npt.NDArray[np.uint32]
    to_name: list[npt.NDArray[np.int64]]
    source: str


class Offer(NamedTuple):
    """Points offered as one object: their indices and, when known, its class and instance."""

    indices: npt.NDArray[np.int64]
    semantic: Optional[int]
    instance: Optional[int]


def _sam_of(session: Session):
    """The session's segmenter when it is SAM (it encodes windows); None for a stand-in: geometry only."""
    segmenter = session.segmenter
    return segmenter if hasattr(segmenter, "encode_view") else None


def prelabels(session: Session, *, ontology: Optional[Ontology] = None, model=None, model_name: str = "") -> Prelabels:
    """Pre-labels of a session's scan: ``model``'s (a ``Prelabeler``) when given, else zero-shot proposals.

    The session's labels are not changed (``Session.prelabel`` writes the result into its
    unlabelled points).
    """
    from .proposals import ProposalConfig, prelabels as proposal_labels, propose

    config = ProposalConfig(preset=session.preset)
    if model is not None:
        return _model_prelabels(session, model, model_name, config, ontology)
    suggested, _ = session.suggest()  # 0 everywhere until two classes are labelled (here or in the frames near it)
    proposals = propose(session.prepared, _sam_of(session), config, ontology=ontology,
                        suggested=suggested if suggested.any() else None)
    known = [p for p in proposals if p.semantic]
    unknown = [p.indices for p in proposals if not p.semantic]
    return Prelabels(proposal_labels(known, session.labels_copy(), ontology), unknown, "zero-shot proposals")


def _model_prelabels(session: Session, model, model_name: str, config: ProposalConfig,
                     ontology: Optional[Ontology]) -> Prelabels:
    """The model's labels with its clusters made whole, as batch auto-labelling makes them
    (``annotator.batch``, with a model and proposals): each geometric cluster of the points the
    person left takes the class the model gives at least half of it (``proposals.named_by_model``;
    one class and one instance id per object), the ground and mixed clusters keep the model's
    per-point classes. Geometry only: with a model, clusters trimmed by SAM were no better (bench/RESULTS.md,
    "One pre-label rule")."""
    from .proposals import named_by_model, prelabels as proposal_labels, propose

    accepted = session.labels_copy()
    model_labels = np.asarray(model.predict(session.prepared), np.uint32)
    proposals = propose(session.prepared, None, config, ontology=ontology, exclude=accepted != 0)
    named = [p for p in named_by_model(proposals, model_labels) if p.semantic]
    labels = proposal_labels(named, accepted, ontology)
    free = labels == 0
    labels[free] = model_labels[free]
    return Prelabels(labels, [], f"model {model_name}")


def carried_objects(session: Session, carried: npt.NDArray[np.uint32], *,
                    ontology: Optional[Ontology] = None) -> list[Offer]:
    """Each thing in ``carried`` (N,) (an instance of a class that is not stuff) prompts SAM with click +
    box on the session's scan; its mask, less points labelled otherwise, is offered with its class and instance.

    Without SAM (a stand-in segmenter) each thing is offered as its carried points still there.
    """
    from .proposals import ProposalConfig, refine_region

    sam = _sam_of(session)
    proj = session.projection
    owner = proj.is_owner
    offers = []
    labels = session.labels_copy()  # the carried pre-labels are in; one copy for every object
    for label in np.unique(carried[carried >> 16 != 0]):
        semantic, instance = int(label & 0xFFFF), int(label >> 16)
        if ontology is not None and ontology.is_stuff(semantic):
            continue
        points = np.flatnonzero(carried == label)
        region = np.zeros(proj.shape, bool)
        own = points[owner[points]]
        region[proj.pixel_row[own], proj.pixel_col[own]] = True
        mask = refine_region(session.prepared, sam, region, ProposalConfig(preset=session.preset)) if sam else None
        grown = backproject(mask, proj, session.prepared.ranges) if mask is not None else np.zeros(len(carried), bool)
        take = (grown & (labels == 0)) | (labels == label)  # SAM's extra points, and the carried ones still there
        if take.any():
            offers.append(Offer(np.flatnonzero(take), semantic, instance))
    return offers
