"""The frozen visual audit: encoders that embed rendered frames, the manifold and its cost, the audit cell."""
