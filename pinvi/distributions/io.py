"""Model files and model states.

* `load(path)`: any model file pinvi writes (`"gaussian"`, `"banana"`, `"conditional_gaussian"`), checked: a
  missing, empty, truncated or corrupt file, a file of another format, one that lacks a field of its family, or
  one whose fields do not fit together raises `pinvi.files.FileFormatError` naming the file and the problem.
* `model_state(model)` / `model_from_state(fields)`: a model as flat arrays, its unconstrained `params`
  bit-exactly (not the file's Cholesky factors, which a log/exp round trip would change in the last bit) and
  what else defines it (family, covariance type or gates, task normalisation, metadata); the checkpoints of
  `pinvi.inference.loop` store models this way.
"""

import numpy as np

from ..files import FileFormatError, read_npz
from .banana import BananaMixture
from .base import check_metadata
from .conditional import ConditionalGaussianMixture
from .gaussian import GaussianMixture

FAMILIES = {"gaussian": GaussianMixture, "banana": BananaMixture, "conditional_gaussian": ConditionalGaussianMixture}

__all__ = ["FAMILIES", "load", "model_state", "model_from_state"]


def family_class(family, where="model"):
    """The class of a family name; FileFormatError for an unknown one."""
    if family not in FAMILIES:
        raise FileFormatError(f"{where}: unknown model family {family!r} (known: {', '.join(FAMILIES)})")
    return FAMILIES[family]


def load(path):
    """Read a model file of any family (see `save` of each family for the fields)."""
    data = read_npz(path, what="model file")
    if "family" not in data:
        raise FileFormatError(f"model file {str(path)!r} has no 'family' field: not a pinvi model file "
                              f"(its fields: {sorted(data)[:8]})")
    family = str(data["family"])
    cls = family_class(family, f"model file {str(path)!r}")
    missing = [k for k in cls.required_fields(data) if k not in data]
    if missing:
        raise FileFormatError(f"model file {str(path)!r} lacks the field(s) {missing} of a {family} model")
    try:
        return cls.from_fields(data)
    except (ValueError, KeyError, TypeError) as exc:
        raise FileFormatError(f"model file {str(path)!r}: its {family} fields do not fit together: {exc}") from None


def model_state(model, prefix=""):
    """Flat arrays that rebuild `model` exactly (`model_from_state`): family, structure, params, metadata, each
    key led by `prefix` (e.g. "model/", to keep a model among other arrays of one file)."""
    fields = {"family": np.array(model.family)}
    for key, value in model.structure().items():
        fields[f"structure:{key}"] = np.asarray(value)
    for key, value in model.params.items():
        fields[f"param:{key}"] = value.copy()
    for key, value in model.metadata.items():
        fields[f"meta:{key}"] = np.asarray(value)
    return {prefix + k: v for k, v in fields.items()}


def model_from_state(fields, where="checkpoint", prefix=""):
    """The model stored by `model_state` with the same `prefix` among `fields` (other keys are ignored);
    FileFormatError naming `where` if the fields are incomplete."""
    fields = {k[len(prefix):]: v for k, v in fields.items() if k.startswith(prefix)}
    if "family" not in fields:
        raise FileFormatError(f"{where} holds no model (no 'family' field)")
    cls = family_class(str(fields["family"]), where)
    structure = {k[10:]: fields[k] for k in fields if k.startswith("structure:")}
    params = {k[6:]: np.array(fields[k], dtype=float) for k in fields if k.startswith("param:")}
    meta = {k[5:]: fields[k] for k in fields if k.startswith("meta:")}
    meta = cls.read_metadata(meta)
    try:
        return cls.from_state(structure, params, check_metadata(meta))
    except (ValueError, KeyError) as exc:
        raise FileFormatError(f"{where}: its model does not fit together: {exc}") from None
