#include "test.h"
void suite_vehicle(void) {}
