/* Shift a process's wall clock (CLOCK_REALTIME, gettimeofday, time) by COGRL_CLOCK_SHIFT_S
   seconds, leaving the monotonic clocks alone: a host whose clock is off, for the chaos tests.
   Debian's libfaketime 0.9.10 cannot do this under Python 3.11 (with the monotonic clock left
   alone, time.sleep fails with EINVAL: libfaketime issue 426; faked, threading waits hang). */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdlib.h>
#include <sys/time.h>
#include <time.h>

static long shift_s(void) {
    static long shift = 0;
    static int known = 0;
    if (!known) {
        const char *s = getenv("COGRL_CLOCK_SHIFT_S");
        shift = s ? atol(s) : 0;
        known = 1;
    }
    return shift;
}

int clock_gettime(clockid_t clock, struct timespec *ts) {
    static int (*real)(clockid_t, struct timespec *);
    if (!real) real = (int (*)(clockid_t, struct timespec *))dlsym(RTLD_NEXT, "clock_gettime");
    int rc = real(clock, ts);
    if (rc == 0 && (clock == CLOCK_REALTIME || clock == CLOCK_REALTIME_COARSE))
        ts->tv_sec += shift_s();
    return rc;
}

int gettimeofday(struct timeval *restrict tv, void *restrict tz) {
    static int (*real)(struct timeval *restrict, void *restrict);
    if (!real) real = (int (*)(struct timeval *restrict, void *restrict))dlsym(RTLD_NEXT, "gettimeofday");
    int rc = real(tv, tz);
    if (rc == 0) tv->tv_sec += shift_s();
    return rc;
}

time_t time(time_t *out) {
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    if (out) *out = ts.tv_sec;
    return ts.tv_sec;
}
