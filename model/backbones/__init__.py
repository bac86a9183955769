"""Image backbones written in plain torch (torchvision does not import beside the installed torch)."""
