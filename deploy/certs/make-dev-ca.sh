#!/bin/sh
# Make a development CA, router/sensor/observer certificates, user/password credentials and the
# rendered Zenoh configurations, for testing TLS, mTLS, authentication and access control.
#
#   deploy/certs/make-dev-ca.sh [--config-certs-dir DIR] [--plant ID] OUTDIR [SAN...]
#
# OUTDIR receives (keys are mode 600, never commit them):
#   ca.pem ca-key.pem              the development CA (EC P-256, 825 days)
#   router.pem router-key.pem      CN=etpo-router   (server and client auth)
#   sensor.pem sensor-key.pem      CN=etpo-sensor   (client auth, and server auth for peer-to-peer)
#   observer.pem observer-key.pem  CN=etpo-observer
#   usrpwd.txt                     the router's user:password dictionary (random passwords)
#   zenoh/*.json5                  deploy/zenoh/*.json5 with ${ETPO_...} placeholders filled in
#
# Each certificate NAME carries the SANs DNS:localhost, IP:127.0.0.1, IP:::1, DNS:NAME and
# DNS:etpo-NAME (the docker-compose service names), plus every extra SAN given after OUTDIR
# (e.g. IP:192.0.2.10 DNS:router.example.org): list each name or address that a node is reached
# at (the router's, and the sensor's for peer-to-peer), since Zenoh checks the name on connect.
#
# --config-certs-dir DIR   the certificate directory written into the configurations (default:
#                          OUTDIR as an absolute path); use /etc/etpo/certs for docker-compose,
#                          which mounts OUTDIR there.
# --plant ID               the plant whose keys the sensor and observer may write (default: *,
#                          every plant); see docs/deploy.md for one user per plant.
#
# An existing CA in OUTDIR is reused, so certificates can be added without redistributing ca.pem;
# existing passwords in usrpwd.txt are kept. Needs openssl and a POSIX shell, nothing else.
set -eu

usage() {
    echo "usage: $0 [--config-certs-dir DIR] [--plant ID] OUTDIR [SAN...]" >&2
    exit 2
}

config_dir=""
plant="*"
while [ $# -gt 0 ]; do
    case "$1" in
        --config-certs-dir) [ $# -ge 2 ] || usage; config_dir=$2; shift 2 ;;
        --plant) [ $# -ge 2 ] || usage; plant=$2; shift 2 ;;
        -h|--help) sed -n '2,28p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        --) shift; break ;;
        -*) echo "$0: unknown option $1" >&2; usage ;;
        *) break ;;
    esac
done
[ $# -ge 1 ] || usage
out=$1
shift

command -v openssl >/dev/null 2>&1 || { echo "$0: openssl is not installed" >&2; exit 2; }
case "$plant" in
    '*') ;;
    *[!A-Za-z0-9_.-]*|[!A-Za-z0-9]*|'') echo "$0: invalid plant id '$plant'" >&2; exit 2 ;;
esac
for san in "$@"; do
    case "$san" in
        IP:*|DNS:*) ;;
        *) echo "$0: SAN '$san' must start with IP: or DNS:" >&2; exit 2 ;;
    esac
done

here=$(cd "$(dirname "$0")" && pwd)
templates="$here/../zenoh"
mkdir -p "$out" "$out/zenoh"
out=$(cd "$out" && pwd)
[ -n "$config_dir" ] || config_dir=$out
umask 077

extra=""
for san in "$@"; do extra="$extra,$san"; done

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT INT TERM

newkey() {
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
}

if [ ! -s "$out/ca.pem" ] || [ ! -s "$out/ca-key.pem" ]; then
    newkey "$out/ca-key.pem"
    openssl req -x509 -new -key "$out/ca-key.pem" -sha256 -days 825 \
        -subj "/O=etpo development/CN=etpo development CA $(date -u +%Y%m%dT%H%M%SZ)" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -addext "subjectKeyIdentifier=hash" \
        -out "$out/ca.pem"
    chmod 644 "$out/ca.pem"
fi

# leaf NAME: NAME.pem and NAME-key.pem signed by the CA, CN=etpo-NAME.
leaf() {
    sans="DNS:localhost,IP:127.0.0.1,IP:::1,DNS:$1,DNS:etpo-$1$extra"
    cat >"$tmp/$1.ext" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$sans
subjectKeyIdentifier=hash
authorityKeyIdentifier=keyid
EXT
    newkey "$out/$1-key.pem"
    openssl req -new -key "$out/$1-key.pem" -subj "/O=etpo development/CN=etpo-$1" -out "$tmp/$1.csr"
    openssl x509 -req -in "$tmp/$1.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" -CAcreateserial \
        -CAserial "$tmp/ca.srl" -sha256 -days 825 -extfile "$tmp/$1.ext" -out "$out/$1.pem" 2>/dev/null
    openssl verify -CAfile "$out/ca.pem" "$out/$1.pem" >/dev/null
    chmod 644 "$out/$1.pem"
}
for name in router sensor observer; do leaf "$name"; done

# Passwords: kept if already in usrpwd.txt, otherwise random (hex, so safe in JSON5 and sed).
password_of() {
    pw=""
    [ -f "$out/usrpwd.txt" ] && pw=$(sed -n "s/^$1://p" "$out/usrpwd.txt" | head -n 1)
    [ -n "$pw" ] || pw=$(openssl rand -hex 16)
    printf '%s' "$pw"
}
sensor_pw=$(password_of sensor)
observer_pw=$(password_of observer)
printf 'sensor:%s\nobserver:%s\n' "$sensor_pw" "$observer_pw" >"$out/usrpwd.txt"

# Render the configuration templates; awk takes the values from the environment, so no
# character of a path needs escaping.
umask 022
for template in "$templates"/*.json5; do
    [ -f "$template" ] || continue
    ETPO_CERTS_DIR=$config_dir ETPO_PLANT=$plant \
    ETPO_SENSOR_PASSWORD=$sensor_pw ETPO_OBSERVER_PASSWORD=$observer_pw \
    awk '{
        n = split("ETPO_CERTS_DIR ETPO_PLANT ETPO_SENSOR_PASSWORD ETPO_OBSERVER_PASSWORD", names, " ")
        for (i = 1; i <= n; i++) {
            token = "${" names[i] "}"
            while ((p = index($0, token)) > 0)
                $0 = substr($0, 1, p - 1) ENVIRON[names[i]] substr($0, p + length(token))
        }
        print
    }' "$template" >"$out/zenoh/$(basename "$template")"
done
# Client configurations hold a password: readable by their owner only.
chmod 600 "$out"/zenoh/*.json5 2>/dev/null || true

echo "development CA and certificates in $out (extra SANs: ${extra#,})"
