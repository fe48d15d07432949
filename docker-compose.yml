# Multi-machine / container topology: a Zenoh router plus one container per service, all from one
# image. Profiles: `sim` (simulated vehicle and mocap) and `lab` (the real platform's link and
# mocap ingest, which come with the drivers issue). The router's port is published on 127.0.0.1 only.
# Lockstep needs the orchestrator's clock; containers run the realtime clock.
#   docker-compose --profile sim up
version: "3.8"

x-service: &service
  image: trailer-rig:latest
  build: .
  depends_on: [router]
  environment:
    OPENBLAS_NUM_THREADS: "1"
  volumes:
    - ./runs:/rig/runs

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--no-multicast-scouting", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "127.0.0.1:7447:7447"
    profiles: [sim, lab]

  controller:
    <<: *service
    command: ["python", "-m", "services.controller", "--scenario", "park_between_trailers", "--clock", "realtime",
              "--connect", "tcp/router:7447"]
    profiles: [sim, lab]

  logger:
    <<: *service
    command: ["python", "-m", "services.logger", "--scenario", "park_between_trailers", "--clock", "realtime",
              "--connect", "tcp/router:7447", "--out", "/rig/runs/compose/run.mcap"]
    profiles: [sim, lab]

  viz:
    <<: *service
    command: ["python", "-m", "services.viz", "--scenario", "park_between_trailers",
              "--connect", "tcp/router:7447", "--rrd", "/rig/runs/compose/run.rrd", "--no-serve"]
    profiles: [sim, lab]

  vehicle-sim:
    <<: *service
    command: ["python", "-m", "services.vehicle", "--scenario", "park_between_trailers", "--clock", "realtime",
              "--connect", "tcp/router:7447", "--vehicle", "sim"]
    profiles: [sim]

  mocap-sim:
    <<: *service
    command: ["python", "-m", "services.mocap", "--scenario", "park_between_trailers", "--clock", "realtime",
              "--connect", "tcp/router:7447", "--mocap", "sim"]
    profiles: [sim]

  vehicle-nxt:
    <<: *service
    command: ["python", "-m", "services.vehicle", "--scenario", "park_between_trailers", "--clock", "realtime",
              "--connect", "tcp/router:7447", "--vehicle", "nxt"]
    devices:
      - "/dev/rfcomm0:/dev/rfcomm0"
    profiles: [lab]

  mocap-qtm:
    <<: *service
    command: ["python", "-m", "services.mocap", "--scenario", "park_between_trailers", "--clock", "realtime",
              "--connect", "tcp/router:7447", "--mocap", "qtm"]
    profiles: [lab]
