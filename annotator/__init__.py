"""Web tool to label reconstructions (video beside its 3D camera path). Not built yet: issue 5."""
