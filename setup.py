from setuptools import find_packages, setup

setup(
    name="zole",
    version="0.1.0",
    description="Zoom and Learn (Pang et al., CVPR 2018) in PyTorch: DispNetC, Caffe-style layers, "
    "Caffe/ONNX converters and onnxruntime CPU inference",
    packages=find_packages(include=["layers", "layers.*", "zole", "zole.*"]),
    package_data={"zole": ["weights/*.pt"]},
    python_requires=">=3.9",
    install_requires=[
        "torch>=2.1",
        "numpy>=1.23",
        "onnx>=1.15",
        "onnxruntime>=1.17",
        "opencv-python-headless>=4.7",
        "h5py>=3.8",
        "tqdm>=4.60",
        "matplotlib>=3.6",
        "numba>=0.59",
    ],
    extras_require={"test": ["pytest>=7"]},
)
