# Conda environment for flownav-minimal: the same packages as pyproject.toml.
#   conda env create -f environment.yml && conda activate flownav-minimal
#   pip install --no-deps torchcfm==1.0.7 && pip install --no-deps -e .
# torchcfm goes in with --no-deps: its own requirements (torchdyn -> torchvision,
# pytorch-lightning) would replace the torch below. For a GPU, replace `cpuonly` with
# `pytorch-cuda=12.4` (or your CUDA version) and add the nvidia channel.
name: flownav-minimal
channels:
  - pytorch
  - conda-forge
dependencies:
  - python=3.11
  - pytorch>=2.1
  - cpuonly
  - numpy>=1.24
  - pyyaml>=6
  - matplotlib>=3.7
  - tqdm>=4.65
  - safetensors>=0.4
  - pot>=0.9
  - jupyterlab>=4
  - ipykernel>=6
  - ipywidgets>=8
  - pytest>=8
  - hypothesis>=6
  - pip
  - pip:
      - diffusers>=0.27
      - transformers>=4.45
      - efficientnet-pytorch==0.7.1
      - opencv-python-headless>=4.8
      - mujoco>=3.1
      - rosbags>=0.11
      - nbmake>=1.5
      - onnx>=1.16
      - onnxruntime>=1.18
      - ruff==0.17.7
