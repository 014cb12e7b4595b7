"""A team's tooling around the pipeline: the CI job that gates the real candidate against the DVC
remote, and a WebDAV server to be that remote where no object storage runs. No DVC stage imports it, so
changing it re-runs nothing."""
