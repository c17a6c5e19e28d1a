"""Model building: scene files, volumes and meshes to tets, springs and the model file."""
