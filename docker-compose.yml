# Postgres, two coordinator replicas on it, and workers that scale:
#   cp .env.example .env   # and fill in the password and both tokens
#   docker compose up -d --build --scale worker=8
# REST: http://127.0.0.1:8080/ and http://127.0.0.1:8081/ (either; they share everything).
# Workers on other hosts: publish on a reachable address (ABS_BIND=0.0.0.0 in .env) and run
#   ABS_WORKER_TOKEN=... abs worker --coordinator http://HOST:50051,http://HOST:50052
services:
  postgres:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: abs
      POSTGRES_DB: abs
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U abs -d abs"]
      interval: 2s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  coordinator-1:
    build: .
    image: abs:latest
    command: ["serve", "--http", "0.0.0.0:8080", "--grpc", "0.0.0.0:50051", "--public-url", "${ABS_PUBLIC_URL:-http://127.0.0.1:8080}"]
    environment:
      ABS_DATABASE_URL: postgres://abs:${POSTGRES_PASSWORD}@postgres:5432/abs
      ABS_API_TOKEN: ${ABS_API_TOKEN:?set ABS_API_TOKEN in .env}
      ABS_WORKER_TOKEN: ${ABS_WORKER_TOKEN:?set ABS_WORKER_TOKEN in .env}
      ABS_LOG_FORMAT: json
    ports:
      - "${ABS_BIND:-127.0.0.1}:8080:8080"
      - "${ABS_BIND:-127.0.0.1}:50051:50051"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      # /readyz: 200 while the database answers (the image has bash, not curl).
      test: ["CMD", "bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/8080 && printf 'GET /readyz HTTP/1.0\\r\\nHost: localhost\\r\\n\\r\\n' >&3 && head -1 <&3 | grep -q ' 200 '"]
      interval: 5s
      timeout: 3s
      retries: 12
    restart: unless-stopped

  coordinator-2:
    image: abs:latest
    command: ["serve", "--http", "0.0.0.0:8080", "--grpc", "0.0.0.0:50051", "--public-url", "${ABS_PUBLIC_URL:-http://127.0.0.1:8081}"]
    environment:
      ABS_DATABASE_URL: postgres://abs:${POSTGRES_PASSWORD}@postgres:5432/abs
      ABS_API_TOKEN: ${ABS_API_TOKEN:?set ABS_API_TOKEN in .env}
      ABS_WORKER_TOKEN: ${ABS_WORKER_TOKEN:?set ABS_WORKER_TOKEN in .env}
      ABS_LOG_FORMAT: json
    ports:
      - "${ABS_BIND:-127.0.0.1}:8081:8080"
      - "${ABS_BIND:-127.0.0.1}:50052:50051"
    depends_on:
      postgres:
        condition: service_healthy
      coordinator-1:
        condition: service_started
    healthcheck:
      test: ["CMD", "bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/8080 && printf 'GET /readyz HTTP/1.0\\r\\nHost: localhost\\r\\n\\r\\n' >&3 && head -1 <&3 | grep -q ' 200 '"]
      interval: 5s
      timeout: 3s
      retries: 12
    restart: unless-stopped

  worker:
    image: abs:latest
    command: ["worker", "--coordinator", "http://coordinator-1:50051,http://coordinator-2:50051", "--jobs", "1"]
    environment:
      ABS_WORKER_TOKEN: ${ABS_WORKER_TOKEN:?set ABS_WORKER_TOKEN in .env}
      ABS_LOG_FORMAT: json
    depends_on:
      coordinator-1:
        condition: service_healthy
      coordinator-2:
        condition: service_healthy
    restart: unless-stopped

volumes:
  postgres-data:
