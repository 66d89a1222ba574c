#!/bin/sh
# Makes the secrets that docker-compose.yml hands to its containers, each a random
# 48-character hex string in its own file, and leaves existing files alone (so the command is
# safe to run again; delete a file to replace that secret).
#
# Usage: deploy/make-secrets.sh [DIR]   (default: secrets/ at the top of the repository, the
#                                        SECRETS_DIR default of docker-compose.yml)
#
# The directory is private to its owner (0700). The files in it are readable by all (0644)
# because compose bind-mounts each file into its container unchanged, where the controller
# runs as uid 10001, not as the owner; the private directory keeps other users of the host out.
set -eu
dir=${1:-$(dirname "$0")/../secrets}
names="api_token mqtt_controller_password mqtt_gateway_password mqtt_weather_password
mqtt_simroom_password"

umask 077
mkdir -p "$dir"
chmod 0700 "$dir"
for name in $names; do
  file="$dir/$name"
  if [ -e "$file" ]; then
    echo "make-secrets: $file exists, kept" >&2
  else
    # no trailing newline: the file's content is the secret, whatever reads it
    od -An -tx1 -N24 /dev/urandom | tr -d ' \n' > "$file"
    echo "make-secrets: $file made" >&2
  fi
  chmod 0644 "$file"
done
