"""Writing a unified dataset in the formats other tools read (`dawn-data export FORMAT`)."""
