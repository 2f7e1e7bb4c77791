#!/usr/bin/env bash
# Write the zenoh access control of one home: who may publish, subscribe and query what on the
# router (deploy/zenohd.json5). Machines are named by their certificate's common name
# (deploy/make-certs.sh makes CN=NAME); anything not allowed here is refused.
#
#   deploy/make-acl.sh [--into FILE] SITE fusion=NAME node=NAME:ID[,ID…]… [reader=NAME…]
#
#   deploy/make-acl.sh --into /etc/cirrus/zenohd.json5 home fusion=fusion \
#       node=edge-1:1 node=edge-2:2 node=edge-kitchen:3,4 reader=homeassistant
#
#   node=NAME:IDS   an edge node: it may publish only under cirrus/SITE/node/ID/** for its own
#                   device IDS (target paths, ranges, CIR windows, odometry, status), hold their
#                   liveliness tokens and answer their status queries
#   fusion=NAME     the fusion service: reads everything the nodes publish and their liveliness,
#                   publishes the map, tracks, tag poses and presence, answers state queries
#   reader=NAME     home automation and other consumers: may only read presence, tracks, tag
#                   poses and the map, and query state
#
# Without --into the block is printed; with it, the block between the lines
# "// BEGIN access_control" and "// END access_control" of FILE is replaced.
set -euo pipefail
usage() { sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//' >&2; exit 64; }
into=""
if [ "${1:-}" = "--into" ]; then
    [ $# -ge 2 ] || usage
    into="$2"
    shift 2
fi
[ $# -ge 2 ] || usage
site="$1"
shift
case "$site" in
    ''|*[[:space:]*\$?#+/]*) echo "make-acl.sh: bad site ${site@Q} (no spaces and none of * \$ ? # + /)" >&2; exit 64 ;;
esac
name_ok() {
    case "$1" in
        ''|*[!A-Za-z0-9._-]*) echo "make-acl.sh: bad name ${1@Q}" >&2; exit 64 ;;
    esac
}
fusion=""
nodes=()
readers=()
for arg in "$@"; do
    case "$arg" in
        fusion=*) fusion="${arg#fusion=}"; name_ok "$fusion" ;;
        node=*:*)
            spec="${arg#node=}"
            name_ok "${spec%%:*}"
            ids="${spec#*:}"
            case "$ids" in
                ''|*[!0-9,]*|,*|*,|*,,*) echo "make-acl.sh: bad device ids ${ids@Q} in ${arg@Q}" >&2; exit 64 ;;
            esac
            for id in ${ids//,/ }; do
                [ "$id" = "$((10#$id))" ] && [ "$id" -le 65535 ] || { echo "make-acl.sh: device id ${id@Q} is not 0–65535 written plainly" >&2; exit 64; }
            done
            nodes+=("$spec")
            ;;
        reader=*) readers+=("${arg#reader=}"); name_ok "${arg#reader=}" ;;
        *) echo "make-acl.sh: what is ${arg@Q}?" >&2; usage ;;
    esac
done
[ -n "$fusion" ] || { echo "make-acl.sh: fusion=NAME is needed" >&2; exit 64; }
# Every name is one subject: no two alike, and none called "readers" (the readers' subject).
all=("$fusion" "readers")
for spec in "${nodes[@]}"; do all+=("${spec%%:*}"); done
dup="$(printf '%s\n' "${all[@]}" | sort | uniq -d | head -1)"
[ -z "$dup" ] || { echo "make-acl.sh: the name ${dup@Q} is used twice" >&2; exit 64; }
for r in "${readers[@]}"; do
    for n in "$fusion" "${nodes[@]%%:*}"; do
        [ "$r" != "$n" ] || { echo "make-acl.sh: ${r@Q} cannot be a reader and a publisher" >&2; exit 64; }
    done
done
args="$site fusion=$fusion"
for spec in "${nodes[@]}"; do args+=" node=$spec"; done
for r in "${readers[@]}"; do args+=" reader=$r"; done

# JSON5 list of quoted items.
list() {
    local out="" x
    for x in "$@"; do out+="${out:+, }\"$x\""; done
    printf '[%s]' "$out"
}
k="cirrus/$site"
block() {
    echo "  // BEGIN access_control: deploy/make-acl.sh $args"
    echo '  access_control: {'
    echo '    enabled: true,'
    echo '    default_permission: "deny",'
    echo '    rules: ['
    local spec name ids id pub=() alive=() status=()
    for spec in "${nodes[@]}"; do
        name="${spec%%:*}"
        ids="${spec#*:}"
        pub=(); alive=(); status=()
        for id in ${ids//,/ }; do
            pub+=("$k/node/$id/**"); alive+=("$k/node/$id/alive"); status+=("$k/node/$id/status")
        done
        echo "      { id: \"node $name publishes\", permission: \"allow\", flows: [\"ingress\"], messages: [\"put\", \"delete\"], key_exprs: $(list "${pub[@]}") },"
        echo "      { id: \"node $name lives\", permission: \"allow\", flows: [\"ingress\"], messages: [\"liveliness_token\"], key_exprs: $(list "${alive[@]}") },"
        echo "      { id: \"node $name answers\", permission: \"allow\", flows: [\"ingress\"], messages: [\"declare_queryable\", \"reply\"], key_exprs: $(list "${status[@]}") },"
        echo "      { id: \"node $name is asked\", permission: \"allow\", flows: [\"egress\"], messages: [\"query\"], key_exprs: $(list "${status[@]}") },"
    done
    echo "      { id: \"fusion reads\", permission: \"allow\", flows: [\"ingress\"], messages: [\"declare_subscriber\", \"declare_liveliness_subscriber\", \"liveliness_query\", \"query\"], key_exprs: [\"$k/node/**\"] },"
    echo "      { id: \"fusion hears\", permission: \"allow\", flows: [\"egress\"], messages: [\"put\", \"delete\", \"liveliness_token\", \"reply\"], key_exprs: [\"$k/node/**\"] },"
    echo "      { id: \"fusion publishes\", permission: \"allow\", flows: [\"ingress\"], messages: [\"put\", \"delete\"], key_exprs: [\"$k/map/**\", \"$k/track/**\", \"$k/tag/**\", \"$k/presence/**\"] },"
    echo "      { id: \"fusion answers\", permission: \"allow\", flows: [\"ingress\"], messages: [\"declare_queryable\", \"reply\"], key_exprs: [\"$k/state/**\"] },"
    echo "      { id: \"fusion is asked\", permission: \"allow\", flows: [\"egress\"], messages: [\"query\"], key_exprs: [\"$k/state/**\"] },"
    if [ "${#readers[@]}" -gt 0 ]; then
        echo "      { id: \"readers read\", permission: \"allow\", flows: [\"ingress\"], messages: [\"declare_subscriber\"], key_exprs: [\"$k/map/**\", \"$k/track/**\", \"$k/tag/**\", \"$k/presence/**\"] },"
        echo "      { id: \"readers hear\", permission: \"allow\", flows: [\"egress\"], messages: [\"put\", \"delete\"], key_exprs: [\"$k/map/**\", \"$k/track/**\", \"$k/tag/**\", \"$k/presence/**\"] },"
        echo "      { id: \"readers ask\", permission: \"allow\", flows: [\"ingress\"], messages: [\"query\"], key_exprs: [\"$k/state/**\"] },"
        echo "      { id: \"readers are answered\", permission: \"allow\", flows: [\"egress\"], messages: [\"reply\"], key_exprs: [\"$k/state/**\"] },"
    fi
    echo '    ],'
    echo '    subjects: ['
    for spec in "${nodes[@]}"; do
        name="${spec%%:*}"
        echo "      { id: \"$name\", cert_common_names: [\"$name\"] },"
    done
    echo "      { id: \"$fusion\", cert_common_names: [\"$fusion\"] },"
    [ "${#readers[@]}" -gt 0 ] && echo "      { id: \"readers\", cert_common_names: $(list "${readers[@]}") },"
    echo '    ],'
    echo '    policies: ['
    for spec in "${nodes[@]}"; do
        name="${spec%%:*}"
        echo "      { subjects: [\"$name\"], rules: [\"node $name publishes\", \"node $name lives\", \"node $name answers\", \"node $name is asked\"] },"
    done
    echo "      { subjects: [\"$fusion\"], rules: [\"fusion reads\", \"fusion hears\", \"fusion publishes\", \"fusion answers\", \"fusion is asked\"] },"
    [ "${#readers[@]}" -gt 0 ] && echo '      { subjects: ["readers"], rules: ["readers read", "readers hear", "readers ask", "readers are answered"] },'
    echo '    ],'
    echo '  },'
    echo '  // END access_control'
}

if [ -z "$into" ]; then
    block
    exit 0
fi
[ -f "$into" ] || { echo "make-acl.sh: no file $into" >&2; exit 66; }
grep -q '^  // BEGIN access_control' "$into" && grep -q '^  // END access_control' "$into" \
    || { echo "make-acl.sh: $into has no '// BEGIN access_control' … '// END access_control' lines" >&2; exit 65; }
tmp="$(mktemp "$into.XXXXXX")"
trap 'rm -f "$tmp"' EXIT
{
    sed '/^  \/\/ BEGIN access_control/,$d' "$into"
    block
    sed '1,/^  \/\/ END access_control/d' "$into"
} >"$tmp"
chmod --reference="$into" "$tmp" 2>/dev/null || true
mv "$tmp" "$into"
trap - EXIT
echo "access control for $site written into $into"
