#!/bin/sh
# Makes the broker's password file from secret files, one per user of the ACL.
#
# Usage: make-passwd.sh SECRETS_DIR ACL_FILE PASSWORD_FILE
#
# For every "user NAME" line of ACL_FILE, SECRETS_DIR/mqtt_NAME_password holds that user's
# password: one line, a trailing newline allowed, no whitespace and no ":" inside (the
# password file's separator). A user without a secret file gets no entry and cannot log in.
# The passwords are hashed by mosquitto_passwd -U (salted PBKDF2-SHA512) and never appear
# on a command line. The broker container runs this at every start (entrypoint.sh), so a
# changed secret takes effect with a restart; the tests run it too.
set -eu

if [ "$#" -ne 3 ]; then
  echo "usage: make-passwd.sh SECRETS_DIR ACL_FILE PASSWORD_FILE" >&2
  exit 2
fi
secrets=$1
acl=$2
out=$3

tab=$(printf '\t')
cr=$(printf '\r')
nl=$(printf '\nx')
nl=${nl%x}

umask 077
tmp="$out.tmp.$$"
trap 'rm -f "$tmp"' EXIT
: > "$tmp"
users=""
for user in $(sed -n 's/^user[[:space:]]\{1,\}\([^[:space:]]\{1,\}\).*/\1/p' "$acl"); do
  file="$secrets/mqtt_${user}_password"
  if [ ! -e "$file" ]; then
    echo "make-passwd: no $file: user $user cannot log in" >&2
    continue
  fi
  password=$(cat "$file")
  case $password in
    "") echo "make-passwd: $file is empty" >&2; exit 1 ;;
    *:*|*" "*|*"$tab"*|*"$cr"*|*"$nl"*)
      echo "make-passwd: $file: a password may not hold whitespace or ':'" >&2; exit 1 ;;
  esac
  printf '%s:%s\n' "$user" "$password" >> "$tmp"
  users="$users $user"
done
if [ -z "$users" ]; then
  echo "make-passwd: no password for any user of $acl in $secrets" >&2
  exit 1
fi
mosquitto_passwd -U "$tmp"
mv -f "$tmp" "$out"
trap - EXIT
echo "make-passwd: $out has the users:$users" >&2
