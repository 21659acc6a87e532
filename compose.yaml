# d2s2-nav in containers: one image, one service per console script, named as the script.
#
# Profiles:
#   cim      the chest-worn computer: its router, the three readers on the real serial devices,
#            fusion, fusion-ins, the man-down alarm (pass-monitor) and the recorder of everything
#            the unit produces
#   sim      the same CIM stack on simulated devices: device-sim serves them on TCP ports as a
#            ser2net serial server would, and each reader opens socket://device-sim:PORT
#            (no pseudo-terminal is shared between containers)
#   station  the base station: its router, bft (the team's web page on :8080), a recorder of the
#            whole team and the live GPX exporter
#
#   docker compose --profile sim --profile station up     everything on one host, simulated
#   docker compose --profile cim up                        on a CIM (see below)
#   docker compose --profile station up                    on the station
#
# On a CIM, say where the station's router is and which serial devices the readers get, e.g.
#   D2S2_UNIT=alpha D2S2_STATION=tcp/station.example:7447 D2S2_DECLINATION_DEG=2.1 \
#   D2S2_IMU_DEV=/dev/ttyUSB0 D2S2_IMU_PORT=/dev/d2s2-imu \
#   D2S2_COMPASS_DEV=/dev/ttyUSB1 D2S2_COMPASS_PORT=/dev/d2s2-compass \
#   D2S2_GPS_DEV=/dev/ttyACM0 D2S2_GPS_PORT=/dev/d2s2-gps docker compose --profile cim up
# Toward a secured station the CIM router takes another config, D2S2_ROUTER_CONFIG (e.g.
# config/tls/router-cim-tls.json5 with D2S2_STATION=tls/HOST:7448, or config/acl/router-cim-acl.json5 and
# D2S2_ZENOH_CONFIG=config/acl/client-unit1.json5 for the CIM's services), with its certificate or
# dictionary files mounted where the config names them (docs/security.md; README "Deploying the CIM
# and the station").

# The CIM's services share its router's network and reach it on loopback: the router's radio rules
# (sensor streams never cross, nav/fused at 1 Hz) apply to every link but loopback, and a service
# that reached its router over the container network would be held to them.
x-cim: &cim
  image: d2s2-nav:latest
  profiles: [cim, sim]
  network_mode: "service:d2s2-router"
  environment:
    D2S2_CONNECT: tcp/127.0.0.1:7447
    D2S2_UNIT: ${D2S2_UNIT:-unit1}
    D2S2_ZENOH_CONFIG: ${D2S2_ZENOH_CONFIG:-}
  depends_on:
    d2s2-router: {condition: service_started}
  restart: unless-stopped

x-reader: &reader
  <<: *cim
  depends_on:
    d2s2-router: {condition: service_started}
    device-sim: {condition: service_started, required: false}    # only in the sim profile

x-station: &station                  # the same at the station: on its router's network, on loopback
  image: d2s2-nav:latest
  profiles: [station]
  network_mode: "service:d2s2-router-station"
  environment:
    D2S2_CONNECT: tcp/127.0.0.1:7447
    D2S2_UNIT: station                 # the station services' own health id
  depends_on:
    d2s2-router-station: {condition: service_started}
  restart: unless-stopped

services:
  d2s2-router:
    image: d2s2-nav:latest
    build: .
    profiles: [cim, sim]
    # downsampling and QoS toward the radio are in the config; they apply to every link but loopback.
    # It listens on loopback only (the config): its services share its network, nothing else dials in
    command: ["d2s2-router", "--config", "${D2S2_ROUTER_CONFIG:-config/router-cim.json5}",
              "--connect", "${D2S2_STATION:-tcp/d2s2-router-station:7447}"]
    restart: unless-stopped

  d2s2-router-station:
    image: d2s2-nav:latest
    build: .
    profiles: [station]
    command: ["d2s2-router", "--config", "config/router-station.json5"]      # listens on 0.0.0.0:7447
    ports: ["7447:7447", "8080:8080"]      # the CIMs' links, and bft's page (bft shares this network)
    restart: unless-stopped

  device-sim:
    image: d2s2-nav:latest
    profiles: [sim]
    # imu on 4001, compass on 4002, gps on 4003; the demo walk, again whenever it ends
    command: ["device-sim", "--scenario", "${D2S2_SCENARIO:-demo}", "--serve", "0.0.0.0:4001"]
    restart: unless-stopped

  imu-reader:
    <<: *reader
    command: ["imu-reader", "--port", "${D2S2_IMU_PORT:-socket://device-sim:4001}", "--baud", "115200"]
    devices: ["${D2S2_IMU_DEV:-/dev/null}:/dev/d2s2-imu"]

  compass-reader:
    <<: *reader
    command: ["compass-reader", "--port", "${D2S2_COMPASS_PORT:-socket://device-sim:4002}", "--baud", "19200"]
    devices: ["${D2S2_COMPASS_DEV:-/dev/null}:/dev/d2s2-compass"]

  gps-reader:
    <<: *reader
    command: ["gps-reader", "--port", "${D2S2_GPS_PORT:-socket://device-sim:4003}", "--baud", "4800"]
    devices: ["${D2S2_GPS_DEV:-/dev/null}:/dev/d2s2-gps"]

  fusion:                 # the compass is magnetic: give the site's declination (east positive, deg)
    <<: *cim
    command: ["fusion", "--aiding", "full", "--declination-deg", "${D2S2_DECLINATION_DEG:-0}"]

  fusion-ins:
    <<: *cim
    command: ["fusion", "--aiding", "ins", "--declination-deg", "${D2S2_DECLINATION_DEG:-0}"]

  pass-monitor:
    <<: *cim
    command: ["pass-monitor"]

  recorder:
    <<: *cim
    command: ["recorder", "-o", "/data/cim.mcap", "--rotate-s", "3600"]
    volumes: ["recordings:/data"]

  bft:
    <<: *station
    command: ["bft", "--web", "0.0.0.0:8080"]

  recorder-station:
    <<: *station
    command: ["recorder", "-o", "/data/station.mcap", "--rotate-s", "3600"]
    volumes: ["recordings:/data"]

  gpx-exporter:
    <<: *station
    command: ["gpx-exporter", "--live", "-o", "/data/team.gpx"]
    volumes: ["recordings:/data"]

volumes:
  recordings:
