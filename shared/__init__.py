"""Domain models both the encoder and the decoder use: skeleton, rotations, cameras, body, renderer."""
