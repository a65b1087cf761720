"""Each consumer's own loading code run on our exports: the official SalsaNext (laserscan.py
projection, the kitti parser, checkpoint loading as user.py does it), semantic-kitti-api
(evaluate_semantics.py, count.py) and mmdetection3d (SemanticKittiDataset through its dataset
config), each check printing PASS or FAIL with the consumer's own error.

    python bench/interop.py --salsanext CHECKOUT --skapi CHECKOUT [--salsanext-python PY]
                            [--mmdet3d-python PY] [--repo ANNOTATOR_CHECKOUT] [--frames 4]

The consumers' code is never copied here: their checkouts are given by path (bring them with
``git clone``), and each runs in a Python of its own when its dependencies clash with ours
(``--salsanext-python``: numpy < 1.24, whose ``np.float`` SalsaNext's SemLaserScan uses, and
scipy; ``--mmdet3d-python``: mmdet3d 1.4, mmengine, mmcv with its ops). ``--repo`` runs another
checkout's ``annotator`` (e.g. the commit before a change) through the same checks.

mmdetection3d here: ``pip install mmdet3d==1.4.0`` with its dependencies fails (one pins
matplotlib 3.5, whose source build downloads freetype), and PyPI has mmcv 2.x only as source,
so: ``mmengine``, ``mmdet==3.2.0 mmdet3d==1.4.0 --no-deps``, mmcv 2.1.0 built from source with
``MMCV_WITH_OPS=1`` (hours on 2 cores), then the modules ``register_all_modules`` asks for.
With mmcv-lite only, the dataset class runs alone (see ``MMDET3D_LITE_DRIVER``).

What is exported: a demo sequence (Ouster-like OS1-64 scans with their no-return points, RELLIS
ontology) with the default ``annotator export``, and an mmdet3d export split by frame ranges.
Two environment shims, stated where they apply: SalsaNext's ``parser.py`` imports torchvision and
never uses it (torchvision's compiled ops do not load beside the local CPU torch wheel), so an
empty module stands in for it; nothing else of theirs is changed.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
RESULTS: list[tuple[str, bool, str]] = []


def check(name: str, ok: bool, detail: str) -> bool:
    RESULTS.append((name, ok, detail))
    print(f"{'PASS' if ok else 'FAIL'}  {name}: {detail}", flush=True)
    return ok


def last_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return lines[-1][:300] if lines else ""


def run(cmd: list, *, env_repo: Path | None = None, cwd: Path | None = None, timeout: int = 1200):
    env = dict(os.environ)
    if env_repo is not None:
        env["PYTHONPATH"] = str(env_repo)
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, cwd=cwd, env=env, timeout=timeout,
                          check=False)


def annotator(repo: Path, *args, timeout: int = 1200):
    return run([sys.executable, "-m", "annotator", *args], env_repo=repo, cwd=repo, timeout=timeout)


# -- SalsaNext: their code in their Python --------------------------------------------------
SALSANEXT_DRIVER = r'''
import json, sys, types, glob, os
import numpy as np
train = sys.argv[1]; export = sys.argv[2]; task = sys.argv[3]
sys.path[:0] = [train, os.path.join(train, "tasks", "semantic")]
out = {}
if task == "laserscan":
    from common.laserscan import SemLaserScan
    import yaml
    cfg = yaml.safe_load(open(sys.argv[4]))
    for path in sorted(glob.glob(os.path.join(export, "sequences", "*", "velodyne", "*.bin"))):
        label = path.replace("/velodyne/", "/labels/").replace(".bin", ".label")
        scan = SemLaserScan(cfg["color_map"], project=True, H=64, W=2048, fov_up=3.0, fov_down=-25.0)
        try:
            scan.open_scan(path)
            scan.open_label(label)
            out[os.path.relpath(path, export)] = {"points": int(scan.size()), "labels": int(len(scan.sem_label)),
                "nan_pitch": int(np.isnan(np.arcsin(scan.points[:, 2] / np.linalg.norm(scan.points, axis=1))).sum()),
                "pixels": int((scan.proj_idx >= 0).sum())}
        except Exception as exc:
            out[os.path.relpath(path, export)] = {"error": f"{type(exc).__name__}: {exc}"}
elif task == "parser":
    sys.modules.setdefault("torchvision", types.ModuleType("torchvision"))  # imported, never used (see bench)
    import yaml
    from tasks.semantic.dataset.kitti.parser import Parser
    data = yaml.safe_load(open(sys.argv[4]))
    sensor = {"name": "os1-64", "type": "spherical", "fov_up": 3, "fov_down": -25,
              "img_prop": {"width": 2048, "height": 64},
              "img_means": data.get("sensor", {}).get("img_means", [12.12, 10.88, 0.23, -1.04, 0.21]),
              "img_stds": data.get("sensor", {}).get("img_stds", [12.32, 11.47, 6.91, 0.86, 0.16])}
    p = Parser(root=export, train_sequences=data["split"]["train"], valid_sequences=data["split"]["valid"],
               test_sequences=data["split"]["test"], labels=data["labels"], color_map=data["color_map"],
               learning_map=data["learning_map"], learning_map_inv=data["learning_map_inv"], sensor=sensor,
               max_points=150000, batch_size=1, workers=0, gt=True, shuffle_train=False)
    item = p.get_train_set().dataset[0]
    out = {"train": p.get_train_size(), "valid": p.get_valid_size(), "classes": p.get_n_classes(),
           "proj": list(item[0].shape), "labelled_pixels": int((item[2] > 0).sum())}
elif task == "checkpoint":
    import torch, torch.nn as nn
    from tasks.semantic.modules.SalsaNext import SalsaNext
    path, classes = sys.argv[4], int(sys.argv[5])
    model = SalsaNext(classes)
    model = nn.DataParallel(model)  # user.py, as it loads its model folder's SalsaNext
    w_dict = torch.load(path, map_location=lambda storage, loc: storage)
    try:
        model.load_state_dict(w_dict["state_dict"], strict=True)
    except RuntimeError as exc:
        out = {"error": str(exc).splitlines()[0] + " " + " ".join(str(exc).split()[:40][-20:])}
    else:
        model.eval()
        x = torch.from_numpy(np.load(sys.argv[6]))
        with torch.no_grad():
            np.save(sys.argv[7], model(x).numpy())
        out = {"loaded": True}
print("RESULT " + json.dumps(out))
'''


def salsanext(py: str, train: Path, export: Path, task: str, *args):
    result = run([py, "-c", SALSANEXT_DRIVER, train, export, task, *args], timeout=900)
    m = re.search(r"^RESULT (.*)$", result.stdout, re.M)
    return json.loads(m.group(1)) if m else {"error": last_line(result.stderr) or last_line(result.stdout)}


def check_salsanext(args, repo: Path, data: Path, export: Path, work: Path) -> None:
    train = Path(args.salsanext) / "train"
    config = next(export.glob("*.yaml"), None)
    source = export
    if not list(export.glob("sequences/*/velodyne/*.bin")):  # a labels-only export: the scans of --format mmdet3d
        source = work / "mm-plain"
        annotator(repo, "export", data, "--out", source, "--format", "mmdet3d", "--no-stats")
        print(f"      (the default export holds no scans; laserscan.py reads those of --format mmdet3d)")
    scans = salsanext(args.salsanext_python, train, source, "laserscan", next(source.glob("*.yaml"), ""))
    errors = {k: v["error"] for k, v in scans.items() if "error" in v} if "error" not in scans else {"all": scans["error"]}
    nan = sum(v.get("nan_pitch", 0) for v in scans.values() if isinstance(v, dict))
    check("SalsaNext laserscan.py projection of every exported scan", bool(scans) and not errors and nan == 0,
          f"{len(scans)} scans; " + (f"errors: {next(iter(errors.values()))}" if errors else
                                     f"NaN pitches {nan}, {sum(v['points'] for v in scans.values()):,} points, "
                                     "as many labels"))
    parsed = salsanext(args.salsanext_python, train, export, "parser", config or "")
    check("SalsaNext kitti parser.py on the data config's split", "error" not in parsed,
          parsed.get("error") or f"train {parsed['train']} / valid {parsed['valid']} scans, {parsed['classes']} "
                                 f"classes, projection {parsed['proj']}, {parsed['labelled_pixels']} labelled pixels")
    check_checkpoints(args, repo, data, work, train)


def check_checkpoints(args, repo: Path, data: Path, work: Path, train: Path) -> None:
    """``annotator train`` at the official width and at the default, loaded as user.py loads a model."""
    import numpy as np

    for name, extra in (("width 32", ["--width", "32", "--config", "rxyzi", "--linear-signal"]), ("default", [])):
        model = work / f"{name.replace(' ', '')}.pt"
        trained = annotator(repo, "train", data, "--minutes", "0.15", "--out", model, "--val-frames", "1",
                            "--threads", "1", *extra)
        if trained.returncode != 0:
            check(f"SalsaNext user.py loads `annotator train` ({name})", False, last_line(trained.stderr))
            continue
        x = np.random.default_rng(0).standard_normal((1, 5, 64, 512)).astype(np.float32)
        np.save(work / "x.npy", x)
        got = salsanext(args.salsanext_python, train, work, "checkpoint", model, "15", work / "x.npy", work / "y.npy")
        detail = got.get("error", "")
        if "error" not in got:
            ours = _our_softmax(repo, model, work)
            diff = float(np.abs(np.load(work / "y.npy") - ours).max())
            detail = f"strict load as saved; softmax equals ours to {diff:.1e}"
        if name == "default":  # width 8 cannot be the official network: a load failure is the right answer
            check("SalsaNext user.py refuses `annotator train`'s default width 8 (the official network is width 32)",
                  "size mismatch" in detail, detail[:160])
        else:
            check(f"SalsaNext user.py loads `annotator train` ({name}) as saved", "error" not in got, detail)
        if name == "default":
            step = annotator(repo, "export-checkpoint", model, "--official", "--out", work / "official")
            check("export-checkpoint --official on the default width refuses in one line",
                  step.returncode == 2 and step.stderr.count("\n") == 1, last_line(step.stderr or step.stdout))


def _our_softmax(repo: Path, model: Path, work: Path):
    import numpy as np

    code = ("import sys, numpy as np, torch; from annotator.prelabel import load_model; "
            "m, _, _ = load_model(sys.argv[1]); x = torch.from_numpy(np.load(sys.argv[2])); "
            "np.save(sys.argv[3], torch.softmax(m(x), 1).detach().numpy())")
    run([sys.executable, "-c", code, model, work / "x.npy", work / "ours.npy"], env_repo=repo)
    return np.load(work / "ours.npy")


# -- semantic-kitti-api ------------------------------------------------------------------------
def check_skapi(args, repo: Path, export: Path, work: Path) -> None:
    api = Path(args.skapi)
    config = next(export.glob("*.yaml"), None)
    if config is None:
        check("semantic-kitti-api on the default export", False, "no data config in the export")
        return
    counted = run([sys.executable, api / "count.py", "--dataset", export, "--config", config], cwd=api)
    rows = re.findall(r"^(\d\d) , (\d+)$", counted.stdout, re.M)
    check("semantic-kitti-api count.py (split.train, valid, test)", counted.returncode == 0 and bool(rows)
          and "doesn't exist" not in counted.stdout,
          f"sequences {rows}" if rows else (last_line(counted.stderr) or last_line(counted.stdout)))
    preds = _predictions(repo, export, work)
    if preds is None:  # still ask it about the data config
        official = run([sys.executable, api / "evaluate_semantics.py", "--dataset", export, "--datacfg", config], cwd=api)
        check("semantic-kitti-api evaluate_semantics.py reads the data config", official.returncode == 0,
              last_line(official.stderr) or last_line(official.stdout))
        return
    official = run([sys.executable, api / "evaluate_semantics.py", "--dataset", export, "--predictions", preds,
                    "--datacfg", config], cwd=api)
    acc = re.search(r"Acc avg (\S+)", official.stdout)
    iou = re.search(r"IoU avg (\S+)", official.stdout)
    ours = annotator(repo, "eval", preds, export, "--json", "--ontology", config)
    mine = json.loads(ours.stdout) if ours.returncode == 0 else {}
    same = bool(iou and mine) and abs(float(iou.group(1)) - mine["miou_official"]) < 5e-4 and \
        abs(float(acc.group(1)) - mine["accuracy_official"]) < 5e-4
    check("semantic-kitti-api evaluate_semantics.py (default --split valid) equals annotator eval",
          official.returncode == 0 and same,
          f"official mIoU {iou.group(1)} acc {acc.group(1)}; ours {mine.get('miou_official', float('nan')):.3f} / "
          f"{mine.get('accuracy_official', float('nan')):.3f}" if iou and acc else last_line(official.stderr))


def _predictions(repo: Path, export: Path, work: Path):
    """Predictions for every exported scan: the width-32 model's, through autolabel and a submission export."""
    model = work / "width32.pt"
    if not model.exists():
        check("predictions for evaluate_semantics.py", False, "no trained model")
        return None
    auto = work / "auto"
    labelled = annotator(repo, "autolabel", export, "--out", auto, "--labels-dir", work / "nobody", "--model", model,
                         "--no-proposals", "--ontology", "rellis")
    if labelled.returncode != 0:
        check("predictions for evaluate_semantics.py (autolabel on the export)", False, last_line(labelled.stderr))
        return None
    preds = work / "preds"
    sub = annotator(repo, "export", export, "--labels-dir", auto, "--out", preds, "--submission", "--no-stats",
                    "--ontology", "rellis")
    if sub.returncode != 0:
        check("predictions for evaluate_semantics.py (submission export)", False, last_line(sub.stderr))
        return None
    return preds


# -- mmdetection3d -------------------------------------------------------------------------------
MMDET3D_DRIVER = r'''
import json, sys
import numpy as np
from mmengine.config import Config
from mmdet3d.registry import DATASETS
from mmdet3d.utils import register_all_modules
register_all_modules()
export, stock = sys.argv[1], sys.argv[2]
sys.path.insert(0, export)  # custom_imports finds the export's dataset class there (as PYTHONPATH=EXPORT does)
out = {}
for split in ("train", "val"):
    cfg = Config.fromfile(f"{export}/mmdet3d_dataset.py")
    loader = cfg[f"{split}_dataloader"].dataset
    loader.pipeline = [p for p in cfg.test_pipeline if p["type"] != "Pack3DDetInputs"]
    ds = DATASETS.build(loader)
    masks = [ds[k]["pts_semantic_mask"] for k in range(len(ds))]
    classes = ds.metainfo["classes"]
    values = np.concatenate(masks)
    out[split] = {"scans": len(ds), "points": int(values.size),
                  "classes": {classes[c] if c < len(classes) else "ignored": int((values == c).sum())
                              for c in np.unique(values)}}
cfg = Config.fromfile(stock)  # the stock semantickitti.py: SemanticKITTI's table reads our raw ids
loader = cfg.train_dataloader.dataset
loader.data_root = export + "/"
loader.pipeline = [p for p in cfg.test_pipeline if p["type"] != "Pack3DDetInputs"]
ds = DATASETS.build(loader)
values = np.concatenate([ds[k]["pts_semantic_mask"] for k in range(len(ds))])
out["stock"] = {ds.metainfo["classes"][c] if c < len(ds.metainfo["classes"]) else "ignored": int((values == c).sum())
                for c in np.unique(values)}
print("RESULT " + json.dumps(out))
'''


# Without mmcv's compiled ops (mmcv-lite), ``mmdet3d.datasets`` does not import: its __init__
# pulls the transforms, whose box structures import mmcv.ops. The dataset classes themselves need
# only mmengine: this driver loads their module files under a bare ``mmdet3d.datasets`` package
# and runs SemanticKittiDataset as it is (pkl, metainfo, get_seg_label_mapping, ignore index);
# the two transforms' one-liners (LoadAnnotations3D: int32 mask % seg_offset; PointSegClassMapping:
# seg_label_mapping[mask]) are done here.
MMDET3D_LITE_DRIVER = r'''
import json, sys, types, os, runpy
import numpy as np
import mmdet3d
pkg = types.ModuleType("mmdet3d.datasets")
pkg.__path__ = [os.path.join(os.path.dirname(mmdet3d.__file__), "datasets")]
sys.modules["mmdet3d.datasets"] = pkg
from mmdet3d.datasets.semantickitti_dataset import SemanticKittiDataset
pkg.SemanticKittiDataset = SemanticKittiDataset
export, stock = sys.argv[1], sys.argv[2]
sys.path.insert(0, export)  # the export's dataset class, as custom_imports finds it
import mmdet3d_classes
def read(metainfo, ann, ignore, cls=SemanticKittiDataset):
    ds = cls(data_root=export + "/", ann_file=ann, metainfo=dict(metainfo), pipeline=[], ignore_index=ignore,
             test_mode=True, serialize_data=False)
    values = []
    for k in range(len(ds)):
        info = ds.get_data_info(k)
        mask = np.fromfile(info["pts_semantic_mask_path"], dtype=np.int32) % 2 ** 16
        values.append(info["seg_label_mapping"][mask])
    values = np.concatenate(values) if values else np.zeros(0, int)
    classes = ds.metainfo["classes"]
    return len(ds), {classes[c] if c < len(classes) else "ignored": int((values == c).sum()) for c in np.unique(values)}
ns = runpy.run_path(os.path.join(export, "mmdet3d_dataset.py"))  # plain Python: the values the config merges
out = {}
for split, pkl in (("train", "semantickitti_infos_train.pkl"), ("val", "semantickitti_infos_val.pkl")):
    n, classes = read({k: v for k, v in ns["metainfo"].items() if k != "_delete_"}, pkl, ns["train_dataloader"]["dataset"]["ignore_index"],
                      getattr(mmdet3d_classes, ns["dataset_type"]))
    out[split] = {"scans": n, "classes": classes}
stock_ns = runpy.run_path(stock)
out["stock"] = read(stock_ns["metainfo"], "semantickitti_infos_train.pkl", 19)[1]
print("RESULT " + json.dumps(out))
'''


def check_mmdet3d(args, repo: Path, data: Path, work: Path) -> None:
    mm = work / "mm"
    made = annotator(repo, "export", data, "--out", mm, "--format", "mmdet3d", "--split", "train=00:0-2", "val=00:3-",
                     "--no-stats", "--ontology", "rellis")
    check("export --format mmdet3d --split train=00:0-2 val=00:3- (one sequence split by frames)", made.returncode == 0,
          last_line(made.stderr) if made.returncode else f"{sorted(p.name for p in mm.glob('*.pkl'))}")
    if made.returncode != 0 or not args.mmdet3d_python:
        if not args.mmdet3d_python:
            print("skip  mmdetection3d's dataset class: no --mmdet3d-python")
        return
    stock = run([args.mmdet3d_python, "-c", "import mmdet3d, os; print(os.path.dirname(mmdet3d.__file__))"]).stdout.strip()
    stock_config = f"{stock}/.mim/configs/_base_/datasets/semantickitti.py"
    result = run([args.mmdet3d_python, "-c", MMDET3D_DRIVER, mm, stock_config])
    lite = "mmcv._ext" in result.stderr or "mmcv.ops" in result.stderr
    if lite:
        print("      mmdet3d.datasets needs mmcv's compiled ops (mmcv-lite has none): the dataset class alone, "
              "the two transforms' one-liners done here")
        result = run([args.mmdet3d_python, "-c", MMDET3D_LITE_DRIVER, mm, stock_config])
    m = re.search(r"^RESULT (.*)$", result.stdout, re.M)
    if not m:
        check("mmdetection3d SemanticKittiDataset on mmdet3d_dataset.py", False, last_line(result.stderr))
        return
    got = json.loads(m.group(1))
    want = _class_counts(repo, mm)
    ok = got["train"]["scans"] == 3 and got["val"]["scans"] == 1 and \
        {k: v for k, v in got["train"]["classes"].items() if k != "ignored"} == want["train"] and \
        {k: v for k, v in got["val"]["classes"].items() if k != "ignored"} == want["val"]
    check(f"mmdetection3d SemanticKittiDataset{' (dataset class)' if lite else ' + its transforms'} via "
          "mmdet3d_dataset.py", ok,
          f"train {got['train']['scans']} scans, val {got['val']['scans']}; classes {got['train']['classes']}")
    print(f"      the stock semantickitti.py on the same files reads: {got['stock']}")


def _class_counts(repo: Path, mm: Path) -> dict:
    """Points per training class name of each split's label files, through our ontology."""
    code = ("import json, pickle, sys, numpy as np; from annotator.core.ontology import load_ontology; "
            "o = load_ontology('rellis'); out = {}\n"
            "for split in ('train', 'val'):\n"
            "    info = pickle.load(open(f'{sys.argv[1]}/semantickitti_infos_{split}.pkl', 'rb'))\n"
            "    t = np.concatenate([o.to_training(np.fromfile(f\"{sys.argv[1]}/{d['pts_semantic_mask_path']}\", '<u4') & 0xFFFF)"
            " for d in info['data_list']])\n"
            "    out[split] = {o.training_name(int(k)): int((t == k).sum()) for k in np.unique(t) if k}\n"
            "print(json.dumps(out))")
    return json.loads(run([sys.executable, "-c", code, mm], env_repo=repo).stdout)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--salsanext", required=True, help="a checkout of the official SalsaNext")
    ap.add_argument("--skapi", required=True, help="a checkout of semantic-kitti-api")
    ap.add_argument("--salsanext-python", default=sys.executable, help="a Python with numpy < 1.24, scipy, torch, yaml")
    ap.add_argument("--mmdet3d-python", default=None, help="a Python with mmdet3d 1.4, mmengine and mmcv (with ops)")
    ap.add_argument("--repo", default=str(HERE), help="the annotator checkout to export with (default this one)")
    ap.add_argument("--frames", type=int, default=4)
    args = ap.parse_args()
    repo = Path(args.repo).resolve()
    work = Path(tempfile.mkdtemp(prefix="bench-interop-"))
    data, export = work / "data", work / "export"
    made = annotator(repo, "demo-data", data, "--frames", str(args.frames))
    assert made.returncode == 0, made.stderr
    print(f"annotator from {repo}; demo sequence of {args.frames} frames in {data}")
    exported = annotator(repo, "export", data, "--out", export)
    check("annotator export DATA --out EXPORT (defaults)", exported.returncode == 0,
          last_line(exported.stdout if exported.returncode == 0 else exported.stderr))
    check_salsanext(args, repo, data, export, work)
    check_skapi(args, repo, export, work)
    check_mmdet3d(args, repo, data, work)
    failed = [name for name, ok, _ in RESULTS if not ok]
    print(f"\n{len(RESULTS) - len(failed)} passed, {len(failed)} failed")
    shutil.rmtree(work, ignore_errors=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
