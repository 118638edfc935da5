#include "test.h"
void suite_sensing(void) {}
