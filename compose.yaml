# The CIM stack on simulated devices plus a station, on one host.
# `docker compose up` starts it; the device simulator shares its
# pseudo-terminals with the readers through the /dev/pts of one container
# namespace, so the simulator and readers run in one "cim-devices" service.
# On a real CIM, drop device-sim and map /dev/ttyUSB* into the readers.
version: "3.8"

x-service: &service
  image: d2s2-nav:latest
  build: .
  environment:
    D2S2_CONNECT: tcp/router:7447
    D2S2_UNIT: unit1
  depends_on: [router]
  restart: unless-stopped

services:
  router:
    image: d2s2-nav:latest
    build: .
    command: ["d2s2-router", "--config", "config/router-cim.json5", "--listen", "tcp/0.0.0.0:7447",
              "--connect", "tcp/station-router:7447"]
    restart: unless-stopped

  station-router:
    image: d2s2-nav:latest
    command: ["d2s2-router", "--config", "config/router-station.json5"]
    restart: unless-stopped

  cim-devices:
    <<: *service
    # device-sim writes the pty paths; the three readers open them.
    command:
      - sh
      - -c
      - >
        device-sim --scenario demo --ports-file /tmp/ports.json &
        while [ ! -s /tmp/ports.json ]; do sleep 0.2; done;
        imu-reader --port $$(python -c 'import json;print(json.load(open("/tmp/ports.json"))["imu"])') &
        compass-reader --port $$(python -c 'import json;print(json.load(open("/tmp/ports.json"))["compass"])') &
        gps-reader --port $$(python -c 'import json;print(json.load(open("/tmp/ports.json"))["gps"])') &
        wait

  fusion:
    <<: *service
    command: ["fusion", "--aiding", "full"]

  fusion-ins:
    <<: *service
    command: ["fusion", "--aiding", "ins"]

  recorder:
    <<: *service
    command: ["recorder", "-o", "/data/cim.mcap"]
    volumes: ["recordings:/data"]

  bft:
    <<: *service
    environment:
      D2S2_CONNECT: tcp/station-router:7447
    depends_on: [station-router]
    command: ["bft", "--web", "0.0.0.0:8080"]
    ports: ["8080:8080"]

  gpx-exporter:
    <<: *service
    environment:
      D2S2_CONNECT: tcp/station-router:7447
    depends_on: [station-router]
    command: ["gpx-exporter", "--live", "-o", "/data/team.gpx"]
    volumes: ["recordings:/data"]

volumes:
  recordings:
