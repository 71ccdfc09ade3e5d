/* A native FMI 2.0 master (no Python of its own), as Simulink or OMSimulator load an FMU:
 * dlopen the FMU's binary, two instances with different body masses stepped in turn, then the
 * first freed and a third instantiated after it (pythonfmu issue 213: the second instantiation
 * after a free crashed), all stepping with time-varying damper voltages. Prints per instance
 * "name k x5" every step, for tests/fmi/test_native_host.py to compare with the offline run.
 *
 * usage: native_host BINARY RESOURCES_URI GUID VR_MASS VR_X5 VR_V1 VR_V2 VR_V3 VR_V4 STEPS
 */
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>

typedef void *Component;
typedef struct {
    void (*logger)(void *, const char *, int, const char *, const char *, ...);
    void *(*allocateMemory)(size_t, size_t);
    void (*freeMemory)(void *);
    void (*stepFinished)(void *, int);
    void *componentEnvironment;
} Callbacks;
typedef Component (*Instantiate)(const char *, int, const char *, const char *, const Callbacks *, int, int);
typedef int (*Setup)(Component, int, double, double, int, double);
typedef int (*Mode)(Component);
typedef int (*SetReal)(Component, const unsigned *, size_t, const double *);
typedef int (*GetReal)(Component, const unsigned *, size_t, double *);
typedef int (*DoStep)(Component, double, double, int);
typedef void (*Free)(Component);

static void logger(void *env, const char *name, int status, const char *category, const char *message, ...) {
    va_list args;
    va_start(args, message);
    fprintf(stderr, "[%s %d %s] ", name, status, category);
    vfprintf(stderr, message, args);
    fprintf(stderr, "\n");
    va_end(args);
}

static void *sym(void *lib, const char *name) {
    void *f = dlsym(lib, name);
    if (!f) { fprintf(stderr, "no %s: %s\n", name, dlerror()); exit(3); }
    return f;
}

struct api { Instantiate inst; Setup setup; Mode enter, exit_, terminate; SetReal set; GetReal get; DoStep step; Free free_; };

static Component start(struct api *a, const char *name, char **argv, double mass) {
    static Callbacks cb = {logger, calloc, free, NULL, NULL};
    Component c = a->inst(name, 1 /* fmi2CoSimulation */, argv[3], argv[2], &cb, 0, 1);
    if (!c) { fprintf(stderr, "%s: fmi2Instantiate failed\n", name); exit(4); }
    unsigned vr = (unsigned)atoi(argv[4]);
    if (a->setup(c, 0, 0.0, 0.0, 1, 1.0) || a->enter(c) || a->set(c, &vr, 1, &mass) || a->exit_(c)) {
        fprintf(stderr, "%s: initialization failed\n", name);
        exit(5);
    }
    return c;
}

static void step(struct api *a, Component c, const char *name, char **argv, int k) {
    unsigned volts[4], x5 = (unsigned)atoi(argv[5]);
    double v[4], out;
    for (int i = 0; i < 4; i++) {
        volts[i] = (unsigned)atoi(argv[6 + i]);
        v[i] = (k / 2) % 50 < 25 ? 0.2 + 0.4 * i : 1.8 - 0.3 * i; /* 500 Hz ticks, a square wave per corner */
    }
    if (a->set(c, volts, 4, v) || a->step(c, k * 1e-3, 1e-3, 1) || a->get(c, &x5, 1, &out)) {
        fprintf(stderr, "%s: step %d failed\n", name, k);
        exit(6);
    }
    printf("%s %d %.17g\n", name, k + 1, out);
}

int main(int argc, char **argv) {
    if (argc != 11) { fprintf(stderr, "usage: see the source\n"); return 2; }
    void *lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL); /* as masters load an FMU: its symbols kept local */
    if (!lib) { fprintf(stderr, "dlopen: %s\n", dlerror()); return 7; }
    struct api a = {sym(lib, "fmi2Instantiate"), sym(lib, "fmi2SetupExperiment"),
                    sym(lib, "fmi2EnterInitializationMode"), sym(lib, "fmi2ExitInitializationMode"),
                    sym(lib, "fmi2Terminate"), sym(lib, "fmi2SetReal"), sym(lib, "fmi2GetReal"),
                    sym(lib, "fmi2DoStep"), sym(lib, "fmi2FreeInstance")};
    int steps = atoi(argv[10]);
    Component one = start(&a, "one", argv, 1100.0), two = start(&a, "two", argv, 1500.0);
    for (int k = 0; k < steps; k++) {
        step(&a, one, "one", argv, k);
        step(&a, two, "two", argv, k);
    }
    a.terminate(one);
    a.free_(one);
    Component three = start(&a, "three", argv, 1300.0);
    for (int k = 0; k < steps; k++) step(&a, three, "three", argv, k);
    a.terminate(two);
    a.free_(two);
    a.terminate(three);
    a.free_(three);
    fflush(stdout);
    return 0;
}
