"""Model packages: a directory with ``manifest.json`` and ONNX graphs.

Loading never executes code from a package: the manifest is JSON, graphs are
ONNX protobufs, and every file name the manifest mentions must resolve inside
the package directory and match its sha256.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from .errors import PackageError

SCHEMA_VERSION = 2  # 2: fixed graph inputs and outputs (the refiner always takes trans, gives ds)
PACKAGE_FORMAT = "abot-edge-package"
GRAPH_NAMES = ("encoder", "decoder_step", "dense_head", "refiner")
REQUIRED_GRAPHS = ("encoder", "decoder_step", "dense_head")


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def safe_member(root: Path, name: str) -> Path:
    """Resolve ``name`` inside ``root``; refuse absolute paths, ``..`` and links out."""
    if not isinstance(name, str) or not name or Path(name).is_absolute() or "\\" in name:
        raise PackageError(f"{str(root)!r}: manifest names file {name!r}, which is not a relative path")
    p = (root / name).resolve()
    if root.resolve() not in p.parents:
        raise PackageError(f"{str(root)!r}: manifest names file {name!r}, which points outside the package")
    return p


DEFAULT_MAP_CONF = 0.1  # a package that does not say


def check_map_conf(value) -> float:
    """A map threshold as a package may carry it (``map_conf``): a sigmoid
    confidence in [0, 1). Raises ``ValueError`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value < 1.0:
        raise ValueError(f"map_conf={value!r} must be a number in [0, 1) (a sigmoid confidence threshold)")
    return float(value)


def check_step_smooth(value) -> float:
    """A step-length filter time constant as a package may carry it
    (``step_smooth_s``, ``abot_edge.stepfilter``): seconds >= 0 (0: the
    filter off). Raises ``ValueError`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0.0 <= value < float("inf")):
        raise ValueError(f"step_smooth_s={value!r} must be a number of seconds >= 0 (0: no step-length filter)")
    return float(value)


@dataclass(frozen=True)
class GraphSpec:
    name: str
    path: Path
    inputs: dict[str, list[int]]
    outputs: dict[str, list[int]]
    flops: int


@dataclass(frozen=True)
class ModelPackage:
    root: Path
    manifest: dict
    graphs: dict[str, GraphSpec]

    @property
    def config(self) -> dict:
        return self.manifest["config"]

    @property
    def height(self) -> int:
        return int(self.manifest["resolution"][0])

    @property
    def width(self) -> int:
        return int(self.manifest["resolution"][1])

    @property
    def window(self) -> int:
        return int(self.manifest["window"])

    @property
    def precision(self) -> str:
        return self.manifest["precision"]

    @property
    def has_refiner(self) -> bool:
        return "refiner" in self.graphs

    @property
    def units(self) -> str:
        """What one unit of the outputs is: "metric" (metres) or "relative"
        (a scene-depth unit that drifts along a stream; Sim(3)-align it)."""
        return str(self.config.get("units", "relative"))

    @property
    def tolerance(self) -> dict:
        return self.manifest.get("tolerance", {})

    @property
    def map_conf(self) -> float:
        """The confidence a map point needs (``run --conf``'s default): the
        package's own, measured for its confidence branch at export
        (``export --map-conf``), else ``DEFAULT_MAP_CONF``."""
        return float(self.manifest.get("map_conf", DEFAULT_MAP_CONF))

    @property
    def step_smooth_s(self) -> float | None:
        """The step-length filter's time constant this model's ``run`` should
        use (``export --step-smooth``: a model whose step follows the speed
        wants a shorter one); None when the package does not say (``run``
        then uses ``stepfilter.DEFAULT_TAU_S``)."""
        v = self.manifest.get("step_smooth_s")
        return None if v is None else float(v)

    @property
    def input_fit(self) -> str:
        """How a frame is fitted to the input (``preprocess.FITS``); packages
        that do not say were trained with ``width``."""
        return str(self.manifest.get("input_fit", "width"))

    @property
    def metric_check(self) -> dict | None:
        """How far the metres held on real recordings at export (``export
        --metric-check``): the Sim(3) scale per recording and ``trusted``."""
        return self.manifest.get("metric_check")

    def scale_warning(self) -> str | None:
        """What a user must hear about the unit, or None when it is measured and held."""
        if self.units != "metric":
            return None
        mc = self.metric_check
        if mc is None:
            return (
                "the package says metres, but its scale was never checked on real footage "
                "(export --metric-check): treat distances as relative until measured"
            )
        if not mc.get("trusted", False):
            scales = ", ".join(f"{k} {v:.2f}" for k, v in mc.get("scales", {}).items())
            lo, hi = mc.get("bounds", METRIC_BOUNDS)
            return (
                f"the metres of this model did not hold on real footage (Sim(3) scale {scales}; trusted within "
                f"{lo}-{hi}): treat distances as relative, or scale them with a known length"
            )
        return None


METRIC_BOUNDS = (0.67, 1.5)


def metric_check_from(validation: dict, bounds: tuple[float, float] = METRIC_BOUNDS) -> dict:
    """A manifest's ``metric_check`` from an ``abot-edge validate`` report:
    the Sim(3) scale of ``run``'s pipeline on every moving recording with
    ground truth (a still camera has no scale), trusted when all are within
    ``bounds``."""
    scales = {}
    for r in validation.get("recordings", []):
        if r.get("still"):
            continue
        s = r.get("pipeline", {}).get("scale")
        if s is not None:
            scales[r["name"]] = float(s)
    if not scales:
        raise ValueError("the validation report has no moving recording with ground truth: nothing to check")
    lo, hi = bounds
    return {
        "scales": scales,
        "bounds": [lo, hi],
        "trusted": all(lo <= s <= hi for s in scales.values()),
        "source": "abot-edge validate: Sim(3) scale of run's pipeline against ground truth",
    }


def load_package(
    model_dir: str | Path, verify_checksums: bool = True, resolution: tuple[int, int] | None = None
) -> ModelPackage:
    """Read and validate a package. Raises ``PackageError`` saying which file
    is wrong and what was expected."""
    root = Path(model_dir)
    mpath = root / "manifest.json"
    if not root.is_dir():
        raise PackageError(
            f"model_dir={str(root)!r} is not a directory; export one with `abot-edge export ... --out DIR`"
        )
    if not mpath.is_file():
        raise PackageError(
            f"model_dir={str(root)!r}: manifest.json missing; export one with `abot-edge export ... --out DIR`"
        )
    try:
        manifest = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PackageError(f"{str(mpath)!r}: not valid JSON ({e})") from None
    if not isinstance(manifest, dict):
        raise PackageError(f"{str(mpath)!r}: expected a JSON object")
    if manifest.get("format") != PACKAGE_FORMAT:
        raise PackageError(f"{str(mpath)!r}: format={manifest.get('format')!r}, expected {PACKAGE_FORMAT!r}")
    version = manifest.get("schema_version")
    if isinstance(version, int) and version < SCHEMA_VERSION:
        src = manifest.get("source", {})
        ck = f" (its checkpoint: {src['file']}, sha256 {str(src.get('sha256', ''))[:12]}...)" if src.get("file") else ""
        raise PackageError(
            f"{str(mpath)!r}: schema_version={version} is older than this SDK's {SCHEMA_VERSION} (graph inputs and "
            f"outputs changed); re-export it: abot-edge export --checkpoint CKPT.safetensors --out DIR{ck}"
        )
    if version != SCHEMA_VERSION:
        raise PackageError(
            f"{str(mpath)!r}: unknown schema_version={version!r}; this SDK reads schema_version={SCHEMA_VERSION} "
            "(re-export the package or upgrade abot-edge)"
        )
    for key in ("config", "resolution", "window", "precision", "graphs", "files"):
        if key not in manifest:
            raise PackageError(f"{str(mpath)!r}: required key {key!r} missing")
    res = manifest["resolution"]
    cfg = manifest["config"]
    if [cfg.get("img_h"), cfg.get("img_w")] != list(res):
        raise PackageError(
            f"{str(mpath)!r}: resolution {res} does not match config {cfg.get('img_h')}x{cfg.get('img_w')}"
        )
    if resolution is not None and tuple(resolution) != tuple(res):
        raise PackageError(
            f"{str(root)!r}: package resolution is {res[0]}x{res[1]}, but {resolution[0]}x{resolution[1]} was "
            "requested; export a package at that resolution (`abot-edge export --height H --width W`)"
        )
    try:
        check_map_conf(manifest.get("map_conf", DEFAULT_MAP_CONF))
        if manifest.get("step_smooth_s") is not None:
            check_step_smooth(manifest["step_smooth_s"])
        from .preprocess import FITS

        if manifest.get("input_fit", "width") not in FITS:
            raise ValueError(f"input_fit={manifest['input_fit']!r} is not one of {FITS}")
    except ValueError as e:
        raise PackageError(f"{str(mpath)!r}: {e}") from None
    files = manifest["files"]
    if not isinstance(files, dict):
        raise PackageError(f"{str(mpath)!r}: 'files' must map file names to sha256")
    for name, digest in files.items():
        p = safe_member(root, name)
        if not p.is_file():
            raise PackageError(f"{str(root)!r}: file {name!r} listed in manifest.json is missing")
        if verify_checksums:
            found = sha256_file(p)
            if found != digest:
                raise PackageError(
                    f"{str(root)!r}: checksum mismatch for {name!r}: expected sha256 {digest}, found {found} "
                    "(the file is corrupted or was changed; re-export or re-download the package)"
                )
    graphs = {}
    for gname, g in manifest["graphs"].items():
        if gname not in GRAPH_NAMES:
            raise PackageError(f"{str(mpath)!r}: unknown graph {gname!r}; known: {GRAPH_NAMES}")
        for f in [g.get("file"), *g.get("external_data", [])]:
            safe_member(root, f)
            if f not in files:
                raise PackageError(f"{str(mpath)!r}: graph {gname!r} file {f!r} has no checksum in 'files'")
        graphs[gname] = GraphSpec(
            name=gname,
            path=safe_member(root, g["file"]),
            inputs={k: list(v["shape"]) for k, v in g["inputs"].items()},
            outputs={k: list(v["shape"]) for k, v in g["outputs"].items()},
            flops=int(g.get("flops", 0)),
        )
    missing = [g for g in REQUIRED_GRAPHS if g not in graphs]
    if missing:
        raise PackageError(f"{str(mpath)!r}: graphs {missing} missing")
    return ModelPackage(root=root, manifest=manifest, graphs=graphs)
