#!/bin/sh
# The broker container's command (docker-compose.yml): the password file from the compose
# secrets under /run/secrets, readable only by the broker's user, then mosquitto in the
# foreground. mosquitto reads the file after dropping root for its own user.
set -eu
sh /mosquitto/config/make-passwd.sh /run/secrets /mosquitto/config/acl /mosquitto/passwd
chown mosquitto:mosquitto /mosquitto/passwd
chmod 0600 /mosquitto/passwd
exec /usr/sbin/mosquitto -c /mosquitto/config/mosquitto.conf
