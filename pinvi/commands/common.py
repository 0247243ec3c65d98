"""What the `pinvi` commands share: the usage error, argument types with clear messages, the output folder."""

import argparse
import json
import math
import os
from pathlib import Path

import numpy as np

__all__ = ["UsageError", "number", "positive_int", "positive_float", "seed", "setting", "writable_folder",
           "json_default"]


class UsageError(Exception):
    pass


def number(name, kind, low, strict):
    """An argparse type: a finite `kind` (int or float) ≥ low (> low when strict), with a message naming `name`."""
    what = {(int, 1, False): "at least 1", (int, 0, False): "a non-negative integer",
            (float, 0, True): "a positive finite number"}[(kind, low, strict)]

    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be {what}, got {text!r}") from None
        if not math.isfinite(v) or v < low or (strict and v == low):
            raise argparse.ArgumentTypeError(f"{name} must be {what}, got {text!r}")
        return v
    return parse


def positive_int(name):
    return number(name, int, 1, False)


def positive_float(name):
    return number(name, float, 0, True)


seed = number("--seed", int, 0, False)


def setting(text):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set takes KEY=VALUE (VALUE as JSON, e.g. lr='{{\"means\": 0.01}}'), "
                                         f"got {text!r}")
    key, value = text.split("=", 1)
    try:
        v = json.loads(value)
    except ValueError:
        v = value
    if isinstance(v, list):
        v = tuple(v)
    return key.strip(), v


def writable_folder(folder):
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".pinvi-write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"cannot write to output folder {str(folder)!r}: {exc.strerror or exc}") from None
    return folder


def json_default(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    return str(v)
