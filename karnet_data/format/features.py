"""The Hugging Face `datasets` features of a shard, written into its Parquet schema metadata.

`datasets` reads the features from the schema metadata key `huggingface` (`{"info": {"features": ...}}`,
what `Dataset.to_parquet` writes); with them, `datasets.load_dataset(DIR)` decodes the image column
(`struct<bytes, path>`) as `Image()` and the action class as a `ClassLabel` with its names, with no
karnet code. Built from the Arrow schema here so that `datasets` stays a test-time dependency.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

import pyarrow as pa

HF_METADATA_KEY = "huggingface"


def _feature(kind: pa.DataType) -> dict[str, Any]:
    if pa.types.is_fixed_size_list(kind):
        return {"feature": _feature(kind.value_type), "length": kind.list_size, "_type": "List"}
    if pa.types.is_list(kind):
        return {"feature": _feature(kind.value_type), "_type": "List"}
    dtype = {"double": "float64", "float": "float32"}.get(str(kind), str(kind))
    return {"dtype": dtype, "_type": "Value"}


def hf_features(
    schema: pa.Schema, *, images: Sequence[str], class_labels: Mapping[str, Sequence[str]]
) -> dict[str, Any]:
    """Features JSON of every column: `images` as Image, `class_labels` as ClassLabel with names."""
    out: dict[str, Any] = {}
    for field in schema:
        if field.name in images:
            out[field.name] = {"_type": "Image"}
        elif field.name in class_labels:
            out[field.name] = {"names": list(class_labels[field.name]), "_type": "ClassLabel"}
        else:
            out[field.name] = _feature(field.type)
    return out


def hf_metadata(features: dict[str, Any]) -> bytes:
    """The value of the `huggingface` schema-metadata key, as `datasets` writes it."""
    return json.dumps({"info": {"features": features}}).encode()
