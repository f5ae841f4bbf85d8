"""Deploying a trained policy outside Python: `unn.export.graph` writes it as one ONNX graph
(``pip install "unn[onnx]"``); `unn.export.torch_bases` holds the torch forms of the numpy A bases
that the export traces."""
