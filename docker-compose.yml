# Written by `rig compose --topology rig_config/topology_compose.toml` from that file: edit it, then
#   rig compose --topology rig_config/topology_compose.toml > docker-compose.yml
# (tests/test_compose.py checks this file is what it writes). A run of the rig in containers: the Zenoh
# router, one agent per host of the topology (a run's processes start in them), and the run's
# orchestrator as a one-shot `scenario run` with the logger and the viz (docs/architecture.md, "Topology").
#   docker-compose --profile sim up --build --exit-code-from orchestrator    # RIG_SCENARIO=NAME for another
#   RIG_NXT_DEVICE=/dev/rfcomm0 RIG_QTM_HOST=192.168.1.20 docker-compose --profile lab up --exit-code-from lab-orchestrator
# Runs land in ./runs (owned by uid 1000, the image's user). The live view: rerun --connect
# rerun+http://127.0.0.1:9876/proxy. The router listens on every address of its own container (the
# others' are not known in advance) and is published on the host's loopback only; the compose network is
# plain TCP: for a bus beyond one machine, secure it (rig_config/lab_secure.toml).
version: "3.8"

x-rig: &rig
  image: trailer-rig:latest
  build: .
  user: "1000:1000"
  environment:
    OPENBLAS_NUM_THREADS: "1"
  volumes:
    - ./runs:/rig/runs

networks:
  rig:
    ipam:
      config:
        - subnet: 172.28.0.0/24

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--no-multicast-scouting", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "127.0.0.1:7447:7447"
    networks: [rig]
    restart: unless-stopped
    profiles: [sim, lab]

  agent-vehicle:
    <<: *rig
    command: ["rig", "agent", "--host", "vehicle", "--connect", "tcp/router:7447"]
    depends_on: [router]
    networks: [rig]
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "rig", "alive", "agent/vehicle", "--connect", "tcp/router:7447"]
      interval: 5s
      timeout: 5s
      retries: 12
    profiles: [sim]

  lab-agent-vehicle:
    <<: *rig
    command: ["rig", "agent", "--host", "vehicle", "--connect", "tcp/router:7447", "--set", "services.vehicle.nxt.port=/dev/rfcomm0"]
    depends_on: [router]
    networks: [rig]
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "rig", "alive", "agent/vehicle", "--connect", "tcp/router:7447"]
      interval: 5s
      timeout: 5s
      retries: 12
    devices:
      - "${RIG_NXT_DEVICE:-/dev/rfcomm0}:/dev/rfcomm0"
    profiles: [lab]

  agent-mocap:
    <<: *rig
    command: ["rig", "agent", "--host", "mocap", "--connect", "tcp/router:7447"]
    depends_on: [router]
    networks: [rig]
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "rig", "alive", "agent/mocap", "--connect", "tcp/router:7447"]
      interval: 5s
      timeout: 5s
      retries: 12
    profiles: [sim]

  lab-agent-mocap:
    <<: *rig
    command: ["rig", "agent", "--host", "mocap", "--connect", "tcp/router:7447", "--set", "services.mocap.qtm.host=${RIG_QTM_HOST:-}"]
    depends_on: [router]
    networks: [rig]
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "rig", "alive", "agent/mocap", "--connect", "tcp/router:7447"]
      interval: 5s
      timeout: 5s
      retries: 12
    profiles: [lab]

  agent-controller:
    <<: *rig
    command: ["rig", "agent", "--host", "controller", "--connect", "tcp/router:7447"]
    depends_on: [router]
    networks: [rig]
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "rig", "alive", "agent/controller", "--connect", "tcp/router:7447"]
      interval: 5s
      timeout: 5s
      retries: 12
    profiles: [sim, lab]

  orchestrator:
    <<: *rig
    command: ["scenario", "run", "${RIG_SCENARIO:-park_between_trailers}", "--connect", "tcp/router:7447", "--topology", "rig_config/topology_compose.toml", "--quiet", "--set", "services.viz.grpc_host=172.28.0.10", "--vehicle", "sim", "--mocap", "sim"]
    depends_on:
      router:
        condition: service_started
      agent-vehicle:
        condition: service_healthy
      agent-mocap:
        condition: service_healthy
      agent-controller:
        condition: service_healthy
    networks:
      rig:
        ipv4_address: 172.28.0.10
    ports:
      - "127.0.0.1:9876:9876"
    restart: "no"
    profiles: [sim]

  lab-orchestrator:
    <<: *rig
    command: ["scenario", "run", "${RIG_SCENARIO:-park_between_trailers}", "--connect", "tcp/router:7447", "--topology", "rig_config/topology_compose.toml", "--quiet", "--set", "services.viz.grpc_host=172.28.0.10", "--lab", "--vehicle", "nxt", "--mocap", "qtm"]
    depends_on:
      router:
        condition: service_started
      lab-agent-vehicle:
        condition: service_healthy
      lab-agent-mocap:
        condition: service_healthy
      agent-controller:
        condition: service_healthy
    networks:
      rig:
        ipv4_address: 172.28.0.10
    ports:
      - "127.0.0.1:9876:9876"
    restart: "no"
    profiles: [lab]
