"""Lens models by name (the names of the command line and of ``calibration.json``)."""

from __future__ import annotations

from typing import Any

from jaxcal._errors import InputError
from jaxcal.models.lens import Division, Fisheye, LensModel, OpenCV, Pinhole, RationalRadial

MODEL_NAMES = (
    "pinhole",
    *(f"opencv{n}" for n in OpenCV.SIZES),
    *(f"{family}-{variable}" for family in ("rational", "polynomial") for variable in ("r", "r2")),
    "division",
    "fisheye",
)


def model_from_name(
    name: str, num_degree: int | None = None, den_degree: int | None = None
) -> LensModel:
    """The lens model called ``name`` (one of :data:`MODEL_NAMES`).

    ``num_degree`` / ``den_degree`` configure the rational and polynomial families (defaults:
    3 over 3 for ``rational-*``, 3 for ``polynomial-*``); they are rejected for other families.

    Raises:
      InputError: unknown name, or degrees given for a family that has none.
    """
    if not isinstance(name, str):
        raise TypeError(f"model name: expected a str, got {type(name).__name__}")
    key = name.strip().lower()
    if key not in MODEL_NAMES:
        raise InputError(f"model name: expected one of {', '.join(MODEL_NAMES)}; got {name!r}")
    family, _, variable = key.partition("-")
    if family in ("rational", "polynomial"):
        n = 3 if num_degree is None else int(num_degree)
        m = 0 if family == "polynomial" else (3 if den_degree is None else int(den_degree))
        if family == "polynomial" and den_degree not in (None, 0):
            raise InputError(f"den_degree: the polynomial family has none, got {den_degree}")
        return RationalRadial(num_degree=n, den_degree=m, variable=variable)
    if num_degree is not None or den_degree is not None:
        raise InputError(f"num_degree/den_degree: model {name!r} has no configurable degrees")
    if key.startswith("opencv"):
        return OpenCV(n=int(key[len("opencv") :]))
    return {"pinhole": Pinhole, "division": Division, "fisheye": Fisheye}[key]()


def as_model(model: str | LensModel) -> LensModel:
    """``model`` itself when it is a :class:`LensModel`, else :func:`model_from_name` of it.

    Raises:
      TypeError: neither a str nor a LensModel. InputError: an unknown name.
    """
    if isinstance(model, str):
        return model_from_name(model)
    if not isinstance(model, LensModel):
        raise TypeError(f"model: expected a model name or LensModel, got {type(model).__name__}")
    return model


def model_from_config(name: str, config: dict[str, Any] | None = None) -> LensModel:
    """The lens model of a ``model`` name plus its ``model_config`` (the dataclass fields a
    ``calibration.json`` records; only the rational/polynomial degrees matter)."""
    config = config or {}
    key = str(name).strip().lower()
    if key.startswith(("rational", "polynomial")):
        num = config.get("num_degree")
        den = config.get("den_degree")
        return model_from_name(key, num, None if key.startswith("polynomial") else den)
    return model_from_name(key)
