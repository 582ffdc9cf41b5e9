#!/bin/sh
# Makes every workspace crate buildable from its manifest alone (empty
# library, `fn main() {}` for each declared target), so that the image's
# dependency layer compiles the dependencies before any source is copied.
set -eu
for toml in */Cargo.toml; do
    dir=$(dirname "$toml")
    mkdir -p "$dir/src"
    [ -f "$dir/src/lib.rs" ] || : > "$dir/src/lib.rs"
    # Each [[bin]]/[[bench]]/[[test]]/[[example]]: its `path`, or the
    # default place of its `name`.
    awk -v dir="$dir" '
        function emit() {
            if (kind == "") return
            if (path == "") {
                if (kind == "bin") path = "src/bin/" name ".rs"
                else if (kind == "bench") path = "benches/" name ".rs"
                else if (kind == "test") path = "tests/" name ".rs"
                else if (kind == "example") path = "examples/" name ".rs"
            }
            if (path != "") print dir "/" path
        }
        /^\[/ {
            emit(); kind = ""; name = ""; path = ""
            if ($0 ~ /^\[\[(bin|bench|test|example)\]\]/) { kind = $0; gsub(/[\[\]]/, "", kind) }
            if ($0 ~ /^\[lib\]/) { kind = "lib" }
            next
        }
        kind != "" && /^name *=/ { v = $0; sub(/^[^"]*"/, "", v); sub(/".*$/, "", v); name = v }
        kind != "" && /^path *=/ { v = $0; sub(/^[^"]*"/, "", v); sub(/".*$/, "", v); path = v }
        END { emit() }
    ' "$toml" | while read -r file; do
        mkdir -p "$(dirname "$file")"
        case "$file" in
            */lib.rs) [ -f "$file" ] || : > "$file" ;;
            *) [ -f "$file" ] || echo 'fn main() {}' > "$file" ;;
        esac
    done
done
