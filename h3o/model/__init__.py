"""The H3O network: backbone + neck, voxel lifter, occupancy head, render fields and auxiliary renderers."""
