#!/bin/sh
# The image's prestart step: migrate the database that ATDN_DATABASE_URL (or the SQLite file in
# ATDN_DATA_DIR) names, then replace this shell with the command, so that it runs as PID 1 and
# gets the container's signals. With no command it runs `atdn serve` on 0.0.0.0:8000.
#
#   atdn-entrypoint                      migrate, then atdn serve --host 0.0.0.0 --port 8000
#   atdn-entrypoint atdn worker          migrate, then the map-building worker
#
# A database that is still starting is retried every PRESTART_WAIT_S seconds (2), PRESTART_TRIES
# times (30); then the entrypoint gives up with exit code 1.
set -eu

if [ "$#" -eq 0 ]; then
    set -- atdn serve --host 0.0.0.0 --port 8000
fi

tries="${PRESTART_TRIES:-30}"
until atdn db upgrade; do
    tries=$((tries - 1))
    if [ "$tries" -le 0 ]; then
        echo "atdn-entrypoint: the database migration failed; giving up" >&2
        exit 1
    fi
    echo "atdn-entrypoint: the database is not ready; retrying in ${PRESTART_WAIT_S:-2} s ($tries tries left)" >&2
    sleep "${PRESTART_WAIT_S:-2}"
done

exec "$@"
