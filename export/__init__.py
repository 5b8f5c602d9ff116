"""torch -> ONNX: split a trained network into front/middle/rear graphs, bundles, Triton."""
