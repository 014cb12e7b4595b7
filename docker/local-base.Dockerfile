# Turns an imported Debian root filesystem (`podman import --arch ...`, made by
# src/edgedrive/pi/containers.py because no registry is reachable on our build machine) into what
# docker/pipeline.Dockerfile and docker/edge.Dockerfile expect of the public python slim image:
# `python` and `pip` on PATH, and pip allowed to install into the system Python (python slim's own
# Python is not Debian's, so it carries no EXTERNALLY-MANAGED marker). Users with a registry never
# need this file.
ARG BASE_IMAGE
FROM ${BASE_IMAGE}
RUN set -e; rm -f /usr/lib/python3*/EXTERNALLY-MANAGED \
    && ln -sf /usr/bin/python3 /usr/local/bin/python \
    && { command -v pip >/dev/null || ln -sf /usr/bin/pip3 /usr/local/bin/pip; } \
    && python --version && pip --version
ENV LANG=C.UTF-8 \
    PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
CMD ["python3"]
