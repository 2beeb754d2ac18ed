"""Checkpoint loading: a checkpoint file read on the CPU with one-line errors (`ConfigError`/`DataError` naming the
file), its tensors checked against the model built from the config, and its processing against the data's."""

from __future__ import annotations

from pathlib import Path

from mtpp.errors import ConfigError, DataError

# data.process keys that change what a trained model is fed: the same sample gets other inputs with another
# value. The other keys choose which samples exist (on_lane_distance), how turns are counted or what the
# inputs are scored against (target). The raster keys count for map_encoder=map only.
INPUT_KEYS = (
    "history_steps",
    "future_steps",
    "frame",
    "smoothing",
    "smoothing_kwargs",
    "max_angle_deg",
    "points_ahead",
    "spacing",
    "lane_radius",
    "extension",
    "max_join_distance",
    "max_join_angle_deg",
    "min_side_offset",
    "min_direction_speed",
)
RASTER_KEYS = ("raster_size", "raster_extent", "raster_resolution")


def input_differences(trained, given, map_encoder: str) -> list[str]:
    """`key=trained value (given value)` for each data.process key in which `given` feeds a model trained on
    `trained` other inputs (INPUT_KEYS, plus RASTER_KEYS for map_encoder=map). Both are ProcessConfig dicts."""
    keys = INPUT_KEYS + (RASTER_KEYS if map_encoder == "map" else ())
    return [f"{k}={trained.get(k)!r} (here {given.get(k)!r})" for k in keys if trained.get(k) != given.get(k)]


def check_trained_processing(hp, process, where: str) -> None:
    """ConfigError naming `where` when data processed as `process` (data.process keys) would feed the model of
    hyper-parameters `hp` other inputs than it was trained on (`hp["process"]`, when the checkpoint has it) or
    inputs of other sizes."""
    from mtpp.data.samples import ProcessConfig
    from mtpp.models.network import shared_size_errors  # torch, only when checking

    given = ProcessConfig(**process).to_dict()
    if hp.get("process") is not None:
        diff = input_differences(ProcessConfig(**hp["process"]).to_dict(), given, hp.get("map_encoder", "lane"))
        if diff:
            raise ConfigError(
                f"{where}: the model was trained on data processed with {', '.join(diff)}: another "
                f"value changes its inputs; keep the checkpoint's processing"
            )
    problems = shared_size_errors(hp, given)
    if problems:
        raise ConfigError(f"{where}: {problems[0]}")


def check_checkpoint(path: str | Path, key: str | None = "ckpt_path") -> dict:
    """Load the checkpoint file `path` (the value of config key `key`; None: an argument of the Python API) on the
    CPU; one-line errors for a missing file, a folder, a truncated file or a file that is not a Lightning
    checkpoint. Returns the loaded dict."""
    import torch

    p = Path(path)
    where, error = (f"{key}={path}", ConfigError) if key else (str(p), DataError)
    if not p.exists():
        raise error(f"{where}: no such checkpoint file")
    if p.is_dir():
        found = sorted(q.name for q in p.rglob("*.ckpt"))[:3]
        hint = f" (it holds {', '.join(found)})" if found else ""
        raise error(f"{where}: is a folder, not a checkpoint file{hint}")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as e:  # truncated zip, not a torch file at all, unpickling errors
        msg = str(e).splitlines()[0] if str(e) else ""
        raise DataError(
            f"{p}: not a readable checkpoint, truncated or of another format ({type(e).__name__}: {msg[:200]})"
        ) from None
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise DataError(f"{p}: not a Lightning checkpoint (no 'state_dict')")
    return ckpt


def load_module(path: str | Path, key: str | None = "ckpt_path", map_location="cpu"):
    """The MTPPModule of checkpoint `path`, rebuilt from its own hyper-parameters; one-line errors (check_checkpoint)
    for a missing, folder, truncated or foreign file, and for tensors that do not fit those hyper-parameters."""
    from mtpp.models.module import MTPPModule

    ckpt = check_checkpoint(path, key)
    if not isinstance(ckpt.get("hyper_parameters"), dict):
        raise DataError(f"{path}: not an MTPP checkpoint (no hyper_parameters to rebuild the model from)")
    try:
        return MTPPModule.load_from_checkpoint(str(path), map_location=map_location)
    except (RuntimeError, TypeError, KeyError, ValueError) as e:
        first = str(e).strip().splitlines()
        raise DataError(
            f"{path}: not a checkpoint of this MTPP version or its tensors do not fit its own "
            f"hyper-parameters ({type(e).__name__}: {' '.join(first[:2])[:300]})"
        ) from None


def check_state_fits(ckpt: dict, path: str | Path, model, optional: tuple[str, ...] = ()) -> None:
    """ConfigError when the checkpoint's tensors do not fit `model` (built from the config), naming the first;
    tensors whose names start with one of `optional` may be missing from the checkpoint (they keep their start).
    DataError when none of them is one of the model's: another model's checkpoint (e.g. Trajectron++'s)."""
    from mtpp.models.residual import loaded_name, loaded_shape

    own = model.state_dict()
    theirs = {loaded_name(k): v for k, v in ckpt["state_dict"].items()}  # older names as they load
    if own and not own.keys() & theirs.keys():
        raise DataError(
            f"{path}: not an MTPP checkpoint: none of its {len(theirs)} tensors is one of the model's "
            f"(e.g. {next(iter(theirs), 'none')!r}); pass a checkpoint written by train.py"
        )
    missing = [k for k in own if k not in theirs and not k.startswith(optional)]
    unexpected = [k for k in theirs if k not in own]
    wrong = [k for k in own if k in theirs and tuple(own[k].shape) != loaded_shape(k, tuple(theirs[k].shape))]
    if not (missing or unexpected or wrong):
        return
    if wrong:
        k = wrong[0]
        detail = (
            f"{len(wrong)} tensors differ in shape, e.g. {k}: checkpoint {tuple(theirs[k].shape)}, "
            f"config {tuple(own[k].shape)}"
        )
    else:
        detail = f"{len(missing)} tensors missing, {len(unexpected)} unexpected (e.g. {(missing or unexpected)[0]})"
    hp = ckpt.get("hyper_parameters") or {}
    shown = {k: hp[k] for k in ("map_encoder", "d_model", "encoder_layers", "decoder_layers", "heads") if k in hp}
    raise ConfigError(
        f"{path}: the checkpoint does not fit the model config: {detail}; use the model settings it "
        f"was trained with ({shown})"
    )
