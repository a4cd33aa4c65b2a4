"""Register two point clouds through `POST /v2/models/{name}/infer` with NVIDIA's stock Open
Inference Protocol client (`pip install 'tritonclient[http]'`), tensors sent in the binary
extension:

    amr serve --port 8000 &
    python examples/tritonclient/register.py examples/bunny/source.npy examples/bunny/target.npy \\
        --url 127.0.0.1:8000 --model indoor --voxel-size 0.002

Prints the 4x4 transform (source into target), `registered` and `confidence` as JSON.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import tritonclient.http as triton


def register(url: str, model: str, source: np.ndarray, target: np.ndarray, **options) -> dict:
    client = triton.InferenceServerClient(url=url)
    inputs = []
    for name, points in (("SOURCE", source), ("TARGET", target)):
        tensor = triton.InferInput(name, list(points.shape), "FP32")
        tensor.set_data_from_numpy(np.ascontiguousarray(points, dtype=np.float32), binary_data=True)
        inputs.append(tensor)
    outputs = [triton.InferRequestedOutput(name, binary_data=False) for name in ("TRANSFORM", "REGISTERED", "CONFIDENCE")]
    result = client.infer(model, inputs, outputs=outputs, parameters={k: v for k, v in options.items() if v is not None})
    registered, confidence = result.as_numpy("REGISTERED"), result.as_numpy("CONFIDENCE")
    return {"transform": result.as_numpy("TRANSFORM").tolist(),
            "registered": None if registered is None else bool(registered[0]),
            "confidence": None if confidence is None else float(confidence[0]),
            "parameters": result.get_response().get("parameters", {})}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("source")
    parser.add_argument("target")
    parser.add_argument("--url", default="127.0.0.1:8000", help="host:port of `amr serve`")
    parser.add_argument("--model", default="indoor")
    parser.add_argument("--voxel-size", type=float)
    parser.add_argument("--hypotheses", type=int)
    args = parser.parse_args()
    answer = register(args.url, args.model, np.load(args.source), np.load(args.target),
                      voxel_size=args.voxel_size, hypotheses=args.hypotheses)
    print(json.dumps(answer, indent=1))


if __name__ == "__main__":
    main()
