# zenohd in front of the wynda service, on one Docker host (docs/OPERATIONS.md).
#   cd deploy && docker compose up -d
# Before: change every password in users.txt, service.json5 (and the devices' configs), and
# regenerate the access_control block of zenohd.json5 for your device ids (make_acl.py).
services:
  zenohd:
    # Pin the release that matches your zenoh-python (wynda is tested with 1.10.x).
    image: eclipse/zenoh:latest
    restart: on-failure
    # The config, users.txt (and tls/ for zenohd-tls.json5), read-only.
    volumes:
      - ./zenohd.json5:/etc/zenoh/zenohd.json5:ro
      - ./users.txt:/etc/zenoh/users.txt:ro
    command: ["-c", "/etc/zenoh/zenohd.json5"]
    # Devices connect here: tcp/<docker host>:7447.
    ports:
      - "7447:7447"
    stop_signal: SIGINT

  wynda:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    restart: on-failure
    depends_on:
      - zenohd
    # Same settings as the host install, but zenohd is the "zenohd" container, not localhost.
    environment:
      WYNDA_CONNECT: '["tcp/zenohd:7447"]'
    volumes:
      - ./wynda.toml:/etc/wynda/wynda.toml:ro
      - ./service.json5:/etc/wynda/service.json5:ro
      - wynda-data:/var/lib/wynda
    stop_signal: SIGINT
    stop_grace_period: 60s

volumes:
  wynda-data:
