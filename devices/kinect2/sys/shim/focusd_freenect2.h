/* focusd's C ABI over libfreenect2 (Kinect V2), the only thing the Rust side calls.
 *
 * Handles are opaque. Every function catches every C++ exception; a function that can fail
 * returns FN2_OK, FN2_TIMEOUT or FN2_ERROR and, on FN2_ERROR, writes a NUL-terminated sentence
 * into `err` (at most `err_len` bytes). The Rust declarations in src/lib.rs mirror this file by
 * hand.
 */
#ifndef FOCUSD_FREENECT2_H
#define FOCUSD_FREENECT2_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FN2_OK 0
#define FN2_TIMEOUT 1
#define FN2_ERROR (-1)

/* Packet pipelines, as bits of fn2_pipelines(). */
#define FN2_PIPELINE_CPU 1
#define FN2_PIPELINE_GL 2
#define FN2_PIPELINE_CL 4
#define FN2_PIPELINE_CUDA 8

/* Log levels, as libfreenect2's Logger::Level. */
#define FN2_LOG_NONE 0
#define FN2_LOG_ERROR 1
#define FN2_LOG_WARNING 2
#define FN2_LOG_INFO 3
#define FN2_LOG_DEBUG 4

#define FN2_DEPTH_WIDTH 512
#define FN2_DEPTH_HEIGHT 424

typedef struct fn2_context fn2_context;
typedef struct fn2_device fn2_device;

/* Receives every library log line at `level` or more severe (the library does not filter).
 * Called from libfreenect2's own threads. */
typedef void (*fn2_log_fn)(void *user, int level, const char *message);

typedef struct fn2_ir_params {
    float fx, fy, cx, cy, k1, k2, k3, p1, p2;
} fn2_ir_params;

typedef struct fn2_depth_info {
    uint32_t width;
    uint32_t height;
    /* Device clock, ticks of 0.125 ms, wrapping. */
    uint32_t timestamp;
    uint32_t sequence;
    /* Zero if the device reported no error for the frame. */
    uint32_t status;
} fn2_depth_info;

/* The library version this shim was compiled against, e.g. "0.2.0". */
const char *fn2_version(void);

/* Bits of the pipelines compiled into the library. */
uint32_t fn2_pipelines(void);

/* Installs the global logger; call once, before any context. */
int fn2_set_logger(int level, fn2_log_fn callback, void *user, char *err, size_t err_len);

fn2_context *fn2_context_new(char *err, size_t err_len);
/* Frees the context; every device opened from it must be freed first. */
void fn2_context_free(fn2_context *ctx);

/* Enumerates the USB bus; returns the number of Kinect V2 found, or FN2_ERROR. */
int fn2_enumerate(fn2_context *ctx, char *err, size_t err_len);
/* The serial of device `index` of the last enumeration into `out`. */
int fn2_serial(fn2_context *ctx, int index, char *out, size_t out_len, char *err, size_t err_len);

/* Opens by serial (when not NULL) or index, with one pipeline bit. NULL on failure. */
fn2_device *fn2_open(fn2_context *ctx, const char *serial, int index, uint32_t pipeline,
                     char *err, size_t err_len);
int fn2_configure(fn2_device *dev, float min_depth_m, float max_depth_m, int bilateral_filter,
                  int edge_aware_filter, char *err, size_t err_len);
/* Starts the depth stream (and colour when asked). Streams cannot be restarted after
 * fn2_stop: free the device and open it again. */
int fn2_start(fn2_device *dev, int color, char *err, size_t err_len);
/* The IR camera's parameters; valid only after fn2_start (read from the device there). */
int fn2_get_ir_params(fn2_device *dev, fn2_ir_params *out, char *err, size_t err_len);
/* Waits up to `timeout_ms` for a depth frame and copies it (millimetres) into `depth_mm`
 * (`capacity` floats, at least FN2_DEPTH_WIDTH * FN2_DEPTH_HEIGHT), releasing it at once.
 * FN2_OK, FN2_TIMEOUT or FN2_ERROR. */
int fn2_wait_depth(fn2_device *dev, int timeout_ms, float *depth_mm, size_t capacity,
                   fn2_depth_info *info, char *err, size_t err_len);
int fn2_stop(fn2_device *dev, char *err, size_t err_len);
/* Stops, closes and frees the device, then its frame listener (which must outlive both). */
void fn2_device_free(fn2_device *dev);

#ifdef __cplusplus
}
#endif

#endif
