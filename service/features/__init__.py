"""Real-photo local features (frozen XFeat on onnxruntime) and the sparse object model
built from them: matching, triangulation from the posed support views, PnP."""
