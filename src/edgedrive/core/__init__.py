"""The pipeline's common ground: typed configs and their composition, the stage wrapper, MLflow tracking, atomic files, statistics."""
