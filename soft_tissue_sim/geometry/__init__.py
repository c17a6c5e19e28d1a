"""Contact geometry: poses and frames, tools, closest points, tool and tissue collision."""
