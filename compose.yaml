# The service and a re-adaptation worker sharing one data folder (bundles, jobs, kept pairs).
#   podman-compose up -d   (or docker compose up -d; S2DHAND_HOST_PORT=... for another port)
#   curl -F view1=@assets/stb/BB_left_0.png -F view2=@assets/stb/BB_right_0.png \
#        http://127.0.0.1:8000/v1/pose
# Settings are S2DHAND_* environment variables (service/config.py); the admin token comes
# from the shell's environment: S2DHAND_ADMIN_TOKEN=... podman-compose up -d
name: s2dhand

services:
  service:
    build:
      context: .
      target: service
    image: localhost/s2dhand-service:latest
    ports:
      # Loopback only; publish on another address deliberately.
      - "127.0.0.1:${S2DHAND_HOST_PORT:-8000}:8000"
    environment:
      S2DHAND_DATA_DIR: /data
      # No value: taken from the shell's environment when set there, else unset (admin off).
      S2DHAND_ADMIN_TOKEN:
      # The service only enqueues adaptation jobs; the worker below claims them.
      S2DHAND_RUNNER: queue
    volumes:
      - data:/data
    restart: unless-stopped

  worker:
    build:
      context: .
      target: worker
    image: localhost/s2dhand-worker:latest
    # `python -m adapter worker` (the image's CMD): claims queued adaptation jobs from the
    # shared data folder's job store, writes the new bundles there; the service picks them up.
    environment:
      S2DHAND_DATA_DIR: /data
    volumes:
      - data:/data
    depends_on:
      - service
    restart: unless-stopped

volumes:
  data: {}
