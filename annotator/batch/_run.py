"""One auto-labelling run over a dataset: checks before anything is written, the two stages on
the local pool or Ray, and the summary (see ``annotator.batch``)."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Optional

import numpy as np

from ..core.atomic import atomic_write_text
from ..core.errors import AnnotatorError, FileAccessError, os_problem
from ..core.labels import read_labels, semantic_of
from ..io import labels_ontology, open_dataset
from ._engines import run_stage
from ._labeler import MODEL_RULES, SOURCE_NAMES, AutolabelConfig, Labeler, keyframes, output_paths
from ._poses import ensure_poses
from ._progress import Progress

RUN_FILE = "autolabel_run.json"  # the configuration OUT was labelled with: a resumed run must match it
SUMMARY_FILE = "autolabel_summary.json"


class Autolabel:
    """One auto-labelling run over a dataset (``annotator autolabel``).

    Args:
        dataset: dataset folder; out: output folder; config: what to do.
        labels_dir: where person labels live (default beside the scans).
        sensor: sensor profile.
        resume: continue the run OUT holds (its configuration must be this one); False refuses
            an OUT that holds a run.
        force: label every frame again, whatever OUT holds.
        truth_as_person: read labels that look like the dataset's ground truth (a demo's, or a
            ``labels_dir`` that is the dataset's own label folders) as person labels anyway.

    Everything that can be refused is refused here, before anything is written.
    """

    def __init__(self, dataset: str | Path, out: str | Path, config: AutolabelConfig = AutolabelConfig(), *,
                 labels_dir: "str | Path | None" = None, sensor: Optional[str] = None, resume: bool = True,
                 force: bool = False, truth_as_person: bool = False) -> None:
        self.out = Path(out)
        if self.out.exists() and not self.out.is_dir():
            raise AnnotatorError(f"{self.out}: --out is a file, not a folder")
        if self.out.resolve() == Path(dataset).resolve():
            raise AnnotatorError(f"{self.out}: --out must not be the dataset folder (its labels are the truth)")
        self.args = (str(dataset), str(out), config, str(labels_dir) if labels_dir else None, sensor)
        self.labeler = Labeler(*self.args)  # the main process's: plans, and labels when in-process
        self.config = config
        self.resume, self.force = resume, force
        if not truth_as_person:
            _refuse_truth(self.labeler, Path(dataset), labels_dir)
        self.record = {"dataset": str(Path(dataset).resolve()), "labels_dir": str(Path(labels_dir).resolve())
                       if labels_dir else None, "sensor": sensor, "model_sha256": _sha256(config.model),
                       "model_rules": MODEL_RULES if config.model else None, "config": config.labels_key()}
        if not force:
            self._check_resume()

    def _check_resume(self) -> None:
        """A run in OUT continues only when asked and only with the configuration it was made with."""
        previous = _read_json(self.out / RUN_FILE)
        done = sum(output_paths(self.out, f)[0].exists() for f in self.labeler.dataset.frames)
        if previous is None and not done:
            return
        if not self.resume:
            raise AnnotatorError(f"{self.out}: holds an autolabel run ({done} frames labelled): --resume to "
                                 "continue it, --force to label every frame again, or another --out")
        if previous is None:
            raise AnnotatorError(f"{self.out}: holds {done} labelled frames but no {RUN_FILE} saying how they were "
                                 "made: --force to label every frame again, or another --out")
        differ = _differences(previous, json.loads(json.dumps(self.record)))
        if differ:
            raise AnnotatorError(f"{self.out}: was labelled with another configuration ({'; '.join(differ[:4])}): "
                                 "--force to label every frame again with this one, or another --out")

    def plan(self) -> tuple[list[int], list[int]]:
        """(keyframes, propagated frames) still to do."""
        lab = self.labeler
        keys = keyframes(lab.dataset, lab.person_frames(), self.config.propagate)
        rest = sorted(set(range(len(lab.dataset))) - set(keys))
        done = (lambda i: output_paths(self.out, lab.dataset.frames[i])[0].exists()) if not self.force else (lambda i: False)
        return [i for i in keys if not done(i)], [i for i in rest if not done(i)]

    def run(self, *, engine: str = "local", workers: int = 1, progress: bool = True) -> dict:
        """Label every frame still to do; returns (and writes as ``autolabel_summary.json``) the summary."""
        check_engine(engine, workers)
        t0 = time.perf_counter()
        _check_writable(self.out)
        atomic_write_text(self.out / RUN_FILE, json.dumps(self.record, indent=1) + "\n")
        keys, rest = self.plan()
        bar = Progress([("keyframes", len(keys)), ("propagated", len(rest))], enabled=progress)
        odometry = ensure_poses(self.labeler, self.out, self.config.odometry, log=bar.message) if rest else {}
        results: dict[int, tuple[str, dict]] = {}
        for stage, frames in ((0, keys), (1, rest)):  # propagation reads the keyframes' output
            bar.start(stage)
            for i, result in run_stage(engine, workers, self.args, stage, frames, self.labeler):
                results[i] = result
                bar.step()
        bar.close()
        return self._summary(results, time.perf_counter() - t0, engine, workers, odometry)

    def _summary(self, results: dict[int, tuple[str, dict]], seconds: float, engine: str, workers: int,
                 odometry: dict) -> dict:
        """This run's outcome, with the classes and sources of every frame OUT holds (a resumed run's too)."""
        lab = self.labeler
        counts, sources, void = Counter(), Counter(), Counter()
        for f in lab.dataset.frames:
            label, source, _ = output_paths(self.out, f)
            if not label.exists():
                continue
            ids, n = np.unique(semantic_of(read_labels(label)), return_counts=True)
            counts.update({lab.ontology.labels.get(int(k), str(int(k))): int(c) for k, c in zip(ids, n)})
            codes, m = np.unique(np.fromfile(source, np.uint8), return_counts=True)
            sources.update({SOURCE_NAMES.get(int(k), str(int(k))): int(c) for k, c in zip(codes, m)})
        for status, reasons in results.values():
            void.update({k: v for k, v in reasons.items() if v})
        failed = {lab.dataset.frames[i].name: status for i, (status, _) in results.items() if status != "ok"}
        summary = {
            "scans": len(lab.dataset), "labelled": len(results) - len(failed),
            "already_done": len(lab.dataset) - len(results), "failed": len(failed), "skipped": failed,
            "seconds": round(seconds, 2),
            "scans_per_minute": round(60 * len(results) / seconds, 2) if seconds > 0 and results else None,
            "engine": engine, "workers": workers, "config": self.record["config"],
            "void_points_this_run": dict(sorted(void.items())), "odometry": odometry,
            "points_per_class": dict(sorted(counts.items())), "points_per_source": dict(sorted(sources.items())),
        }
        atomic_write_text(self.out / SUMMARY_FILE, json.dumps(summary, indent=1) + "\n")
        return summary


def check_engine(engine: str, workers: int) -> None:
    if engine not in ("local", "ray"):
        raise AnnotatorError(f"--engine {engine}: want local or ray")
    if workers < 1:
        raise AnnotatorError(f"--workers {workers}: must be at least 1")


def _refuse_truth(labeler: Labeler, dataset: Path, labels_dir) -> None:
    """Refuse person labels that are the dataset's ground truth: a demo's own labels, or a
    ``labels_dir`` that resolves onto the dataset's own label files."""
    frames = labeler.dataset.frames
    if labels_dir is None:
        demo = [f for f in frames if (f.scan_path.parent.parent / "demo_truth.json").is_file()]
        if demo and any(f.label_path.exists() for f in demo):
            raise AnnotatorError(f"{dataset}: the demo's labels beside its scans are its ground truth, not a "
                                 "person's: give --labels-dir with your labels (an empty folder labels from "
                                 "scratch), or --truth-as-person to use them anyway")
        return
    own = {Path(f.label_path).resolve() for f in open_dataset(dataset, labeler.dataset.sensor).frames}
    if any(Path(f.label_path).resolve() in own for f in frames if f.label_path.exists()):
        raise AnnotatorError(f"{labels_dir}: --labels-dir is the dataset's own label folder, so the person labels "
                             "would be its ground truth: give the folder of your labels, or --truth-as-person")


def _check_writable(out: Path) -> None:
    """A one-line error now, not a traceback later, when OUT cannot be made or written."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".autolabel-probe-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise FileAccessError(out, os_problem(exc, "output folder"), exc.errno) from None


def run_ontology(dataset: str | Path, out: str | Path, labels_dir: "str | Path | None" = None, *,
                 resume: bool = False) -> tuple[str, Optional[str]]:
    """(ontology, a note to show or None) of a run not given one: a resumed run's own (labels that
    appeared since would otherwise refuse the resume), else the packaged ontology that defines
    every class id of the person labels (``labels_dir``'s, else the dataset's own:
    ``io.labels_ontology``), rellis when they say nothing."""
    if resume:
        recorded = ((_read_json(Path(out) / RUN_FILE) or {}).get("config") or {}).get("ontology")
        if isinstance(recorded, str):
            return recorded, None
    name, detected = labels_ontology(dataset, labels_dir=labels_dir)
    return name, (f"ontology {name}, from the labels' class ids (--ontology to choose)" if detected else None)


def _read_json(path: Path) -> Optional[dict]:
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise AnnotatorError(f"{path}: unreadable ({exc}): --force to start the run over") from None


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    """``key: old -> new`` for every leaf that differs."""
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a} -> {b}")
    return out


def _sha256(path: Optional[str]) -> Optional[str]:
    """The model file's digest (a retrained model at the same path is another configuration)."""
    if not path or not Path(path).is_file():
        return None
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()

