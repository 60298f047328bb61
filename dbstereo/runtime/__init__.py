"""The torch-free runtime side of model stages: native implementations the service and
``dbstereo evaluate`` run beside onnxruntime (the torch versions in ``dbstereo/net`` stay the
reference for training and export; parity tests hold each pair together)."""
