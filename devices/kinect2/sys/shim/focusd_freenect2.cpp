// focusd's C ABI over libfreenect2: see focusd_freenect2.h. Facts this file relies on:
// openDevice takes ownership of the pipeline even when it fails (a new one per open);
// destroying the context deletes devices still open (the Rust side frees devices first);
// streams cannot be restarted after stop (close and reopen); frame listeners must outlive
// stop and close; the blocking listener drops new frames until release (each frame is copied
// and released at once).

#include "focusd_freenect2.h"

#include <libfreenect2/config.h>
#include <libfreenect2/frame_listener_impl.h>
#include <libfreenect2/libfreenect2.hpp>
#include <libfreenect2/logger.h>
#include <libfreenect2/packet_pipeline.h>

#include <cstring>
#include <exception>
#include <string>

#if !defined(LIBFREENECT2_API_VERSION) || LIBFREENECT2_API_VERSION < ((0 << 16) | 2)
#error "focusd needs libfreenect2 0.2 or later"
#endif

#ifndef LIBFREENECT2_THREADING_STDLIB
#error "this libfreenect2 was built without C++11 threading (LIBFREENECT2_THREADING_STDLIB is not defined in libfreenect2/config.h): its waitForNewFrame ignores the timeout and can block for hours. Rebuild libfreenect2 with cmake -DENABLE_CXX11=ON and point FREENECT2_PREFIX at that install."
#endif

struct fn2_context {
    libfreenect2::Freenect2 freenect2;
};

struct fn2_device {
    libfreenect2::Freenect2Device *dev;
    libfreenect2::SyncMultiFrameListener *listener;
    bool started;
};

namespace {

void set_error(char *err, size_t err_len, const std::string &message) {
    if (err == nullptr || err_len == 0) {
        return;
    }
    size_t n = message.size() < err_len - 1 ? message.size() : err_len - 1;
    std::memcpy(err, message.data(), n);
    err[n] = '\0';
}

class CallbackLogger : public libfreenect2::Logger {
public:
    CallbackLogger(Level level, fn2_log_fn callback, void *user)
        : callback_(callback), user_(user) {
        level_ = level;
    }
    void log(Level level, const std::string &message) override {
        // The library hands every line to the logger: filter here.
        if (level <= level_ && level != None) {
            callback_(user_, static_cast<int>(level), message.c_str());
        }
    }

private:
    fn2_log_fn callback_;
    void *user_;
};

libfreenect2::PacketPipeline *make_pipeline(uint32_t bit) {
    switch (bit) {
    case FN2_PIPELINE_CPU:
        return new libfreenect2::CpuPacketPipeline();
#ifdef LIBFREENECT2_WITH_OPENGL_SUPPORT
    case FN2_PIPELINE_GL:
        return new libfreenect2::OpenGLPacketPipeline();
#endif
#ifdef LIBFREENECT2_WITH_OPENCL_SUPPORT
    case FN2_PIPELINE_CL:
        return new libfreenect2::OpenCLPacketPipeline();
#endif
#ifdef LIBFREENECT2_WITH_CUDA_SUPPORT
    case FN2_PIPELINE_CUDA:
        return new libfreenect2::CudaPacketPipeline();
#endif
    default:
        return nullptr;
    }
}

} // namespace

#define FN2_GUARD_BEGIN try {
#define FN2_GUARD_END(fail)                                                                   \
    }                                                                                         \
    catch (const std::exception &e) {                                                         \
        set_error(err, err_len, std::string("libfreenect2 threw: ") + e.what());              \
        return fail;                                                                          \
    }                                                                                         \
    catch (...) {                                                                             \
        set_error(err, err_len, "libfreenect2 threw an unknown exception");                   \
        return fail;                                                                          \
    }

extern "C" {

const char *fn2_version(void) { return LIBFREENECT2_VERSION; }

uint32_t fn2_pipelines(void) {
    uint32_t bits = FN2_PIPELINE_CPU;
#ifdef LIBFREENECT2_WITH_OPENGL_SUPPORT
    bits |= FN2_PIPELINE_GL;
#endif
#ifdef LIBFREENECT2_WITH_OPENCL_SUPPORT
    bits |= FN2_PIPELINE_CL;
#endif
#ifdef LIBFREENECT2_WITH_CUDA_SUPPORT
    bits |= FN2_PIPELINE_CUDA;
#endif
    return bits;
}

int fn2_set_logger(int level, fn2_log_fn callback, void *user, char *err, size_t err_len) {
    FN2_GUARD_BEGIN
    if (callback == nullptr || level < FN2_LOG_NONE || level > FN2_LOG_DEBUG) {
        set_error(err, err_len, "fn2_set_logger needs a callback and a level 0-4");
        return FN2_ERROR;
    }
    // The library keeps the logger for the process's lifetime: it is never freed.
    libfreenect2::setGlobalLogger(new CallbackLogger(
        static_cast<libfreenect2::Logger::Level>(level), callback, user));
    return FN2_OK;
    FN2_GUARD_END(FN2_ERROR)
}

fn2_context *fn2_context_new(char *err, size_t err_len) {
    FN2_GUARD_BEGIN
    return new fn2_context();
    FN2_GUARD_END(nullptr)
}

void fn2_context_free(fn2_context *ctx) {
    try {
        delete ctx;
    } catch (...) {
    }
}

int fn2_enumerate(fn2_context *ctx, char *err, size_t err_len) {
    FN2_GUARD_BEGIN
    return ctx->freenect2.enumerateDevices();
    FN2_GUARD_END(FN2_ERROR)
}

int fn2_serial(fn2_context *ctx, int index, char *out, size_t out_len, char *err,
               size_t err_len) {
    FN2_GUARD_BEGIN
    std::string serial = ctx->freenect2.getDeviceSerialNumber(index);
    if (serial.empty()) {
        set_error(err, err_len, "no Kinect V2 at index " + std::to_string(index));
        return FN2_ERROR;
    }
    set_error(out, out_len, serial);
    return FN2_OK;
    FN2_GUARD_END(FN2_ERROR)
}

fn2_device *fn2_open(fn2_context *ctx, const char *serial, int index, uint32_t pipeline,
                     char *err, size_t err_len) {
    FN2_GUARD_BEGIN
    libfreenect2::PacketPipeline *p = make_pipeline(pipeline);
    if (p == nullptr) {
        set_error(err, err_len, "that packet pipeline is not compiled into this libfreenect2");
        return nullptr;
    }
    // openDevice owns `p` from here on, whether it succeeds or not.
    libfreenect2::Freenect2Device *dev = serial != nullptr
                                             ? ctx->freenect2.openDevice(std::string(serial), p)
                                             : ctx->freenect2.openDevice(index, p);
    if (dev == nullptr) {
        set_error(err, err_len,
                  "libfreenect2 could not open the Kinect V2 (see its log lines above: USB "
                  "permissions, a busy device or an unsupported USB 3 controller)");
        return nullptr;
    }
    fn2_device *d = new fn2_device();
    d->dev = dev;
    d->listener = nullptr;
    d->started = false;
    return d;
    FN2_GUARD_END(nullptr)
}

int fn2_configure(fn2_device *d, float min_depth_m, float max_depth_m, int bilateral_filter,
                  int edge_aware_filter, char *err, size_t err_len) {
    FN2_GUARD_BEGIN
    libfreenect2::Freenect2Device::Config c;
    c.MinDepth = min_depth_m;
    c.MaxDepth = max_depth_m;
    c.EnableBilateralFilter = bilateral_filter != 0;
    c.EnableEdgeAwareFilter = edge_aware_filter != 0;
    d->dev->setConfiguration(c);
    return FN2_OK;
    FN2_GUARD_END(FN2_ERROR)
}

int fn2_start(fn2_device *d, int color, char *err, size_t err_len) {
    FN2_GUARD_BEGIN
    if (d->started || d->listener != nullptr) {
        set_error(err, err_len,
                  "the Kinect V2 streams were started before; libfreenect2 cannot restart "
                  "them: free the device and open it again");
        return FN2_ERROR;
    }
    unsigned int types = libfreenect2::Frame::Depth;
    if (color != 0) {
        types |= libfreenect2::Frame::Color;
    }
    d->listener = new libfreenect2::SyncMultiFrameListener(types);
    d->dev->setIrAndDepthFrameListener(d->listener);
    if (color != 0) {
        d->dev->setColorFrameListener(d->listener);
    }
    if (!d->dev->startStreams(color != 0, true)) {
        set_error(err, err_len, "libfreenect2 could not start the Kinect V2's depth stream");
        return FN2_ERROR;
    }
    d->started = true;
    return FN2_OK;
    FN2_GUARD_END(FN2_ERROR)
}

int fn2_get_ir_params(fn2_device *d, fn2_ir_params *out, char *err, size_t err_len) {
    FN2_GUARD_BEGIN
    if (!d->started) {
        set_error(err, err_len,
                  "the IR camera parameters are read from the device only when it starts: "
                  "call fn2_start first");
        return FN2_ERROR;
    }
    libfreenect2::Freenect2Device::IrCameraParams p = d->dev->getIrCameraParams();
    out->fx = p.fx;
    out->fy = p.fy;
    out->cx = p.cx;
    out->cy = p.cy;
    out->k1 = p.k1;
    out->k2 = p.k2;
    out->k3 = p.k3;
    out->p1 = p.p1;
    out->p2 = p.p2;
    return FN2_OK;
    FN2_GUARD_END(FN2_ERROR)
}

int fn2_wait_depth(fn2_device *d, int timeout_ms, float *depth_mm, size_t capacity,
                   fn2_depth_info *info, char *err, size_t err_len) {
    FN2_GUARD_BEGIN
    if (!d->started) {
        set_error(err, err_len, "the Kinect V2's depth stream is not started");
        return FN2_ERROR;
    }
    libfreenect2::FrameMap frames;
    if (!d->listener->waitForNewFrame(frames, timeout_ms)) {
        return FN2_TIMEOUT;
    }
    int status = FN2_OK;
    libfreenect2::FrameMap::iterator it = frames.find(libfreenect2::Frame::Depth);
    if (it == frames.end() || it->second == nullptr) {
        set_error(err, err_len, "libfreenect2 delivered a frame set without depth");
        status = FN2_ERROR;
    } else {
        libfreenect2::Frame *f = it->second;
        size_t n = f->width * f->height;
        if (f->bytes_per_pixel != sizeof(float) || n > capacity) {
            set_error(err, err_len,
                      "libfreenect2 delivered a depth frame of " + std::to_string(f->width) +
                          "x" + std::to_string(f->height) + " with " +
                          std::to_string(f->bytes_per_pixel) +
                          " bytes per pixel; expected 512x424 floats");
            status = FN2_ERROR;
        } else {
            std::memcpy(depth_mm, f->data, n * sizeof(float));
            info->width = static_cast<uint32_t>(f->width);
            info->height = static_cast<uint32_t>(f->height);
            info->timestamp = f->timestamp;
            info->sequence = f->sequence;
            info->status = f->status;
        }
    }
    // Release at once: the listener drops every new frame until then.
    d->listener->release(frames);
    return status;
    FN2_GUARD_END(FN2_ERROR)
}

int fn2_stop(fn2_device *d, char *err, size_t err_len) {
    FN2_GUARD_BEGIN
    if (d->started && !d->dev->stop()) {
        set_error(err, err_len, "libfreenect2 could not stop the Kinect V2's streams");
        return FN2_ERROR;
    }
    return FN2_OK;
    FN2_GUARD_END(FN2_ERROR)
}

void fn2_device_free(fn2_device *d) {
    if (d == nullptr) {
        return;
    }
    try {
        if (d->started) {
            d->dev->stop();
        }
        d->dev->close();
        // Deleting the device removes it from its context and frees its pipeline.
        delete d->dev;
    } catch (...) {
    }
    try {
        delete d->listener;
    } catch (...) {
    }
    delete d;
}

} // extern "C"
