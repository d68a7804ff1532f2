/* Callgrind's collection switch, called from the counted child (harness/timing/instructions.py) around the
   invokes it counts, so that the process start, whose instruction count varies from run to run on ONNX Runtime,
   is never counted. Built on first use with the system's C compiler and valgrind's own header. */
#include <valgrind/callgrind.h>

void count_toggle(void) { CALLGRIND_TOGGLE_COLLECT; }
