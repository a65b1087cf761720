"""Batch auto-labelling of a dataset: pre-labels per scan, propagation across frames, on one
machine or spread with Ray.

One pipeline, two stages, the same code whoever runs it::

    run = Autolabel("/data/sequences", out="/data/auto", config=AutolabelConfig(propagate=5),
                    labels_dir="/data/mine")
    summary = run.run(engine="local", workers=2)

1. *Keyframes*: every frame when ``propagate`` is 0; else every ``propagate``-th frame of a
   sequence and every frame a person has labelled. Each gets its person labels (never
   changed), and pre-labels in the valid points they leave: a trained model
   (``annotator.prelabel``) and/or zero-shot proposals (``annotator.proposals``; SAM is not
   asked about clusters a person labelled, and a fully labelled keyframe gets no pre-labels at
   all). With both, each cluster takes the model's class of at least half the points it labels
   there (one class per object, an instance id per thing; SAM is not asked) and the ground
   keeps the model's per-point classes (``bench/autolabel.py --model`` measures both): the
   labels the app's "Pre-label scan" gives (``annotator.assist``). Without a model the
   ground's regions are named as ``annotator.proposals`` names them (the ontology's smooth and
   rough ground classes for the smoothest and roughest kinds of surface) and clusters stay
   void: no point is marked "proposal" without a class, and the summary counts the void
   points by reason.
2. *Propagated frames* (the others): labels carried from the nearer keyframes, in world
   coordinates (the sequence's poses, or KISS-ICP's, always reported):
   ``annotator.propagation.propagate``. With a model only a keyframe's person labels are carried:
   where they do not reach, each frame gets the pre-labels a keyframe would (the model's, with
   proposals its clusters named by the model), made on that frame.

Every frame writes, atomically and in this order, ``NAME.source`` (uint8 per point: 0 none,
1 person, 2 propagated, 3 model, 4 proposal), ``NAME.confidence`` (float16 in [0, 1]) and
last ``NAME.label`` (SemanticKITTI), under ``OUT/sequences/XX/labels/``; a frame whose label
file exists is done. ``OUT/autolabel_run.json`` holds the configuration: a resumed run must
ask for the same one. Refused before anything is written: person labels that are the
dataset's ground truth, an OUT that cannot be written, a run OUT holds that was not asked
to resume. A frame that fails is reported and the run goes on; the summary says how many.

``Labeler`` is the unit of work: a callable class that opens the dataset and its models once,
then labels the frames of each batch it is handed. The local engine runs it in-process or in
a process pool (workers end when the run's process dies, SIGKILL included); the Ray engine
hands it to ``ray.data.Dataset.map_batches`` unchanged, on the cluster ``RAY_ADDRESS`` names
or on a local one. Ray workers write into ``OUT`` themselves, so on a cluster ``OUT`` and the
dataset must be on a shared file system.
"""

from ._labeler import (SOURCE_MODEL, SOURCE_NAMES, SOURCE_NONE, SOURCE_PERSON, SOURCE_PROPAGATED, SOURCE_PROPOSAL,
                       AutolabelConfig, FrameLabels, Labeler, keyframes, odometry_path, output_paths)
from ._poses import ensure_poses, odometry_report
from ._run import RUN_FILE, SUMMARY_FILE, Autolabel, check_engine, run_ontology

__all__ = [
    "SOURCE_MODEL", "SOURCE_NAMES", "SOURCE_NONE", "SOURCE_PERSON", "SOURCE_PROPAGATED", "SOURCE_PROPOSAL",
    "Autolabel", "AutolabelConfig", "FrameLabels", "Labeler", "RUN_FILE", "SUMMARY_FILE", "check_engine", "ensure_poses",
    "keyframes", "odometry_path", "odometry_report", "output_paths", "run_ontology",
]
