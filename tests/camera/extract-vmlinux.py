"""Extract the ELF vmlinux from a Debian bzImage (XZ payload), so QEMU can boot it through
its PVH entry point without decompressing in the guest (slow under TCG)."""
import lzma
import sys

data = open(sys.argv[1], "rb").read()
off = data.find(b"\xfd7zXZ\x00")
while off >= 0:
    try:
        out = lzma.LZMADecompressor().decompress(data[off:])
        if out[:4] == b"\x7fELF":
            open(sys.argv[2], "wb").write(out)
            sys.exit(0)
    except lzma.LZMAError:
        pass
    off = data.find(b"\xfd7zXZ\x00", off + 1)
sys.exit("no XZ-compressed ELF kernel found in " + sys.argv[1])
