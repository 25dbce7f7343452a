"""The command-line tools. Each is a script (``python tools/infer_onnx.py --help``); setup.py
installs this folder as ``zole.tools`` for the console entry points of ``zole.commands``."""
