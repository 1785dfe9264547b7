"""Encodings of inputs to the decoder (positional encoding; later the pretrained image encoder)."""
