# The hil image: every process of the stack (hil router, record, relay, device, master, slave)
# and the compose helpers (python -m hil.compose), from this repository.
#
#   docker build -t hil:local .         (docker compose up --build does it for you)
#
# The package and its dependencies are installed at build time; nothing is fetched when a
# container runs. The processes run as the unprivileged user "hil" (uid 1000).
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app

# dependencies first (a layer that survives edits of the code), then the package itself
COPY pyproject.toml README.md ./
COPY hil ./hil
RUN pip install . && rm -rf build hil.egg-info

# the files a run reads by relative path from /app: scenarios, device files, network profiles,
# Zenoh configurations and the certificate helper
COPY scenarios ./scenarios
COPY devices ./devices
COPY netem_profiles ./netem_profiles
COPY deploy ./deploy

# hil resolves a bare profile name (--set network.forward=lan) in <source checkout>/netem_profiles;
# with a regular (non-editable) install that folder is next to site-packages, so point it at /app's
RUN ln -s /app/netem_profiles "$(python -c 'from hil.netem.profile import PROFILE_DIR; print(PROFILE_DIR)')"

RUN useradd --create-home --uid 1000 --user-group hil \
    && mkdir -p /runs /run/hil \
    && chown hil:hil /runs /run/hil
USER hil

# fills {t0_ns} from the conductor's file, drops options left empty by unset variables, then
# execs the command (see hil/compose/container.py)
ENTRYPOINT ["python", "-m", "hil.compose", "exec", "--"]
CMD ["hil", "--help"]
