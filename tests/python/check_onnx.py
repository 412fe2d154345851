"""Runs onnx.checker.check_model(full_check=True) on each file given and prints, per file, one
JSON line with its inputs, outputs and metadata_props (tests/export.rs reads them)."""

import json
import sys

import onnx

for path in sys.argv[1:]:
    m = onnx.load(path)
    onnx.checker.check_model(m, full_check=True)
    dims = lambda v: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
    print(json.dumps({
        "path": path,
        "ir_version": m.ir_version,
        "opset": [o.version for o in m.opset_import if o.domain == ""][0],
        "inputs": {i.name: dims(i) for i in m.graph.input},
        "outputs": {o.name: dims(o) for o in m.graph.output},
        "metadata": {p.key: p.value for p in m.metadata_props},
    }))
