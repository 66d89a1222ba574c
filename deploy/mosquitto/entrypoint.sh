#!/bin/sh
# The broker container's entry point (docker-compose.yml), in place of the image's own: that
# one runs `chown -R mosquitto /mosquitto`, which fails on every file of this read-only
# directory at every start. Here: the password file from the compose secrets under
# /run/secrets, readable only by the broker's user, the data directory given to that user,
# then mosquitto in the foreground. mosquitto reads the file after dropping root for its user.
# Works with eclipse-mosquitto:2 and with Debian's mosquitto package (both install
# /usr/sbin/mosquitto and mosquitto_passwd, and have the user "mosquitto").
set -eu
sh /mosquitto/config/make-passwd.sh /run/secrets /mosquitto/config/acl /mosquitto/passwd
chown mosquitto:mosquitto /mosquitto/passwd
chmod 0600 /mosquitto/passwd
mkdir -p /mosquitto/data
chown mosquitto:mosquitto /mosquitto/data
exec /usr/sbin/mosquitto -c /mosquitto/config/mosquitto.conf
