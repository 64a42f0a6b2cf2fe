/* JPEG -> RGB through libjpeg-turbo's libjpeg API, with the settings Pillow's JpegDecode.c
 * leaves in place (islow integer IDCT, fancy upsampling, no colour quantization), so graspd's
 * pixels are the official code's PIL pixels. libjpeg reports fatal errors through error_exit,
 * which must not return: we longjmp back here and hand the message to Rust. */
#include <setjmp.h>
#include <stddef.h>
#include <stdio.h>
#include <string.h>
#include <jpeglib.h>
#include <jerror.h>

struct graspd_jerr {
    struct jpeg_error_mgr pub;
    jmp_buf jump;
    int truncated;
};

static void graspd_error_exit(j_common_ptr cinfo) {
    struct graspd_jerr *e = (struct graspd_jerr *)cinfo->err;
    longjmp(e->jump, 1);
}

/* Warnings (extraneous bytes, bad Huffman codes) are not fatal, as in Pillow, except data that
 * ends early (end of file, or a marker inside a scan): libjpeg would pad the picture with grey
 * and PIL would too for a marker; graspd refuses such a picture instead of grasping from it. */
static void graspd_emit_message(j_common_ptr cinfo, int level) {
    struct graspd_jerr *e = (struct graspd_jerr *)cinfo->err;
    if (level < 0) {
        cinfo->err->num_warnings++;
        if (cinfo->err->msg_code == JWRN_JPEG_EOF || cinfo->err->msg_code == JWRN_HIT_MARKER) e->truncated = 1;
    }
}

static void copy_message(j_common_ptr cinfo, char *msg, size_t cap) {
    char buf[JMSG_LENGTH_MAX];
    (*cinfo->err->format_message)(cinfo, buf);
    snprintf(msg, cap, "%s", buf);
}

/* Returns 0 on success. out == NULL: header only (size and components). Otherwise decodes into
 * out (out_cap bytes, width*height*3 needed) as packed RGB; grayscale is replicated into all three
 * channels, as PIL's convert("RGB") does. Returns 1 on a libjpeg error (msg set), 2 when the
 * colour space has no RGB conversion here (CMYK/YCCK), 3 when out is too small, 4 truncated. */
int graspd_jpeg_decode(const unsigned char *data, unsigned long len, unsigned char *out, size_t out_cap,
                       unsigned *width, unsigned *height, int *components, char *msg, size_t msg_cap) {
    struct jpeg_decompress_struct cinfo;
    struct graspd_jerr jerr;
    /* volatile: read after longjmp */
    volatile int rc = 0;
    memset(&cinfo, 0, sizeof cinfo);
    cinfo.err = jpeg_std_error(&jerr.pub);
    jerr.pub.error_exit = graspd_error_exit;
    jerr.pub.emit_message = graspd_emit_message;
    jerr.truncated = 0;
    if (setjmp(jerr.jump)) {
        copy_message((j_common_ptr)&cinfo, msg, msg_cap);
        jpeg_destroy_decompress(&cinfo);
        return 1;
    }
    jpeg_create_decompress(&cinfo);
    jpeg_mem_src(&cinfo, data, len);
    jpeg_read_header(&cinfo, TRUE);
    *width = cinfo.image_width;
    *height = cinfo.image_height;
    *components = cinfo.num_components;
    if (cinfo.jpeg_color_space == JCS_CMYK || cinfo.jpeg_color_space == JCS_YCCK) {
        snprintf(msg, msg_cap, "CMYK/YCCK JPEG (%d components): no RGB conversion", cinfo.num_components);
        jpeg_destroy_decompress(&cinfo);
        return 2;
    }
    if (out == NULL) {
        jpeg_destroy_decompress(&cinfo);
        return 0;
    }
    /* Pillow's settings (JpegDecode.c without draft mode): these are libjpeg's defaults, set
     * explicitly so that a different library build cannot change them. */
    cinfo.out_color_space = JCS_RGB;
    cinfo.dct_method = JDCT_ISLOW;
    cinfo.do_fancy_upsampling = TRUE;
    cinfo.do_block_smoothing = TRUE;
    cinfo.quantize_colors = FALSE;
    cinfo.scale_num = 1;
    cinfo.scale_denom = 1;
    jpeg_start_decompress(&cinfo);
    if (cinfo.output_components != 3 || (size_t)cinfo.output_width * cinfo.output_height * 3 > out_cap) {
        snprintf(msg, msg_cap, "decoder output %ux%u x%d does not fit the %zu-byte buffer", cinfo.output_width,
                 cinfo.output_height, cinfo.output_components, out_cap);
        jpeg_destroy_decompress(&cinfo);
        return 3;
    }
    while (cinfo.output_scanline < cinfo.output_height) {
        JSAMPROW row = out + (size_t)cinfo.output_scanline * cinfo.output_width * 3;
        jpeg_read_scanlines(&cinfo, &row, 1);
    }
    if (jerr.truncated) {
        snprintf(msg, msg_cap, "JPEG data ends early (truncated picture)");
        rc = 4;
        jpeg_abort_decompress(&cinfo);
    } else {
        jpeg_finish_decompress(&cinfo);
    }
    jpeg_destroy_decompress(&cinfo);
    return rc;
}
